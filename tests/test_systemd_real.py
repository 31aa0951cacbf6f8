"""Both units, hardened as shipped, under a real systemd 252 booted as PID 1 in namespaces.

The box (``tests/systemd_box.py``) holds copies of ``systemd/dpccs-*.service`` that
differ from the shipped files only in the program path of ``ExecStart=`` (this
checkout's entry points, as in ``tests/test_systemd_units.py``), plus a test-only
drop-in per unit: its output to a log file (there is no journald in the box) and,
for the edge, ``DeviceAllow=char-pts rw`` (a pseudo-terminal stands in for the
RS232 port). The ``dpccs`` system user exists only in the box's ``/etc`` overlay,
and the pty of ``dpccs-fake-drive`` is given to the ``dialout`` group, so the
edge reaches its port through ``SupplementaryGroups=dialout`` as on a board.

What is asserted: ``Type=notify`` readiness, the watchdog restarting a stopped
(SIGSTOP) main process, a crash restarted, exit 2 not restarted, SIGTERM ending
in the drive's SAFE within ``TimeoutStopSec=``, writes outside the allowed paths
refused, owner-only files (``UMask=``), and no "Operation not permitted" in any
log (``SystemCallFilter=`` with ``SystemCallErrorNumber=EPERM``). Waits are polls
of ``systemctl show`` with deadlines; none of them asserts a duration.

Skipped where systemd cannot boot (not root, no systemd, no cgroups), except in
CI (``CI`` set), which must run them.
"""

from __future__ import annotations

import csv
import grp
import os
import pwd
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from systemd_box import SHARED, BoxUnavailable, SystemdBox, UnitState, unit_copy

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
EDGE, CLOUD = "dpccs-edge.service", "dpccs-cloud.service"
KEY = bytes(range(32)).hex()
#: The pool's UDP port inside the box (the box shares the host's network).
CLOUD_PORT = 47931
TTY = f"{SHARED}/tty"
WAIT = 60.0  # bound of any wait; never reached when things work

CLOUD_TOML = f"""\
[listen]
host = "127.0.0.1"
port = {CLOUD_PORT}
[pool]
workers = 1
control_socket = "/run/dpccs/cloud.sock"
[telemetry]
recording = "/var/lib/dpccs/cloud.rrd"
[[nodes]]
id = 1
key_id = 1
key_file = "keys/node-1.key"
sample_period_s = 0.02
horizon = 10
columns = 30
u_min_rad = -0.7
u_max_rad = 0.7
"""

EDGE_TOML = f"""\
node_id = 1
key_id = 1
key_file = "keys/node-1.key"
sample_period_s = 0.02
[cloud]
host = "127.0.0.1"
port = {CLOUD_PORT}
[local]
host = "127.0.0.1"
[serial]
port = "{TTY}"
timeout_s = 0.008
[actuator]
min_rad = -0.7
max_rad = 0.7
[fallback]
reference_m = 0.2
[session]
hello_retry_s = 0.2
hello_retry_max_s = 1.0
counter_file = "/var/lib/dpccs/edge-counter"
"""


def _free_id() -> int:
    """A system uid and gid unused on the host (the box's /etc starts as the host's)."""
    for n in range(999, 900, -1):
        try:
            pwd.getpwuid(n)
            continue
        except KeyError:
            pass
        try:
            grp.getgrgid(n)
            continue
        except KeyError:
            return n
    raise RuntimeError("no free system uid")


def _home_binds() -> str:
    """Drop-in lines that make an interpreter or checkout under a home directory reachable.

    ``ProtectHome=yes`` hides /root and /home, where a developer's (or CI's) Python
    and checkout may live; a deployment has them in /usr and /opt. ``tmpfs`` hides
    them as well, and only the installation is bound back, read-only.
    """
    homes = (Path("/root"), Path("/home"), Path("/run/user"))
    needed = {Path(sys.base_prefix).resolve(), Path(sys.prefix), REPO}
    binds = sorted(str(p) for p in needed if any(p.is_relative_to(h) for h in homes))
    if not binds:
        return ""
    return "ProtectHome=tmpfs\n" + "".join(f"BindReadOnlyPaths={b}\n" for b in binds)


def _stage(root: Path, uid: int) -> None:
    units = root / "units"
    units.mkdir(parents=True)
    home = _home_binds()
    for name, program in ((EDGE, "dpccs-edge"), (CLOUD, "dpccs-cloud")):
        unit_copy(name, program, units)
        dropin = units / f"{name}.d"
        dropin.mkdir()
        pty = "# A pseudo-terminal stands in for the RS232 port.\nDeviceAllow=char-pts rw\n"
        (dropin / "test.conf").write_text(
            f"[Service]\nStandardOutput=append:{SHARED}/{name}.log\nStandardError=inherit\n"
            + home
            + (pty if name == EDGE else "")
        )
    etc = root / "dpccs"
    (etc / "keys").mkdir(parents=True)
    (etc / "cloud.toml").write_text(CLOUD_TOML)
    (etc / "edge.toml").write_text(EDGE_TOML)
    key = etc / "keys" / "node-1.key"
    key.write_text(KEY + "\n")
    key.chmod(0o600)
    os.chown(key, uid, uid)


@pytest.fixture(scope="module")
def box(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SystemdBox]:
    root = tmp_path_factory.mktemp("systemd-box")
    stage = root / "stage"
    uid = _free_id()
    try:
        _stage(stage, uid)
        machine = SystemdBox(stage, {"dpccs": (uid, uid)})
        machine.boot()
    except BoxUnavailable as err:
        if os.environ.get("CI"):
            pytest.fail(f"a real systemd is required in CI: {err}")
        pytest.skip(str(err))
    try:
        yield machine
    finally:
        machine.kill()


@pytest.fixture(scope="module")
def drive(box: SystemdBox, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``dpccs-fake-drive`` on a pty linked at :data:`TTY`, group dialout; yields its CSV."""
    log = tmp_path_factory.mktemp("drive") / "commands.csv"
    proc = subprocess.Popen(
        [str(BIN / "dpccs-fake-drive"), "--link", str(box.path(TTY)), "--log-commands", str(log)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == str(box.path(TTY))
    pts = os.readlink(box.path(TTY))
    # As udev leaves a serial port on a board: root:dialout 0660.
    os.chown(pts, 0, grp.getgrnam("dialout").gr_gid)
    os.chmod(pts, 0o660)
    try:
        yield log
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def until(box: SystemdBox, unit: str, cond: Callable[[UnitState], bool], what: str) -> UnitState:
    """Poll the unit's state until ``cond`` holds (the deadline only stops a hung test)."""
    deadline = time.monotonic() + WAIT
    while True:
        state = box.state(unit)
        if cond(state):
            return state
        if time.monotonic() > deadline:
            raise AssertionError(
                f"{unit}: timed out waiting for {what}; last {state}\n{log(box, unit)}"
            )
        time.sleep(0.05)


def log(box: SystemdBox, unit: str) -> str:
    try:
        return box.path(f"{SHARED}/{unit}.log").read_text(errors="replace")
    except OSError:
        return ""


def running(state: UnitState) -> bool:
    return state.active == "active" and state.sub == "running"


def ensure_running(box: SystemdBox, unit: str) -> UnitState:
    box.systemctl("start", unit)
    return until(box, unit, running, "active (running)")


# ---------------------------------------------------------------------- readiness


def test_cloud_is_active_once_it_serves_with_owner_only_files(box: SystemdBox) -> None:
    # Type=notify: `systemctl start` returns when the pool sent READY=1.
    box.systemctl("start", CLOUD)
    state = box.state(CLOUD)
    assert running(state), state
    # STATUS= sent with READY=1 (no edge is up yet in this module).
    assert state.status_text == "serving 1 nodes, 0 bound, 1/1 workers alive", state
    # The socket the pool serves on is open by then.
    assert box.path("/run/dpccs/cloud.sock").is_socket()
    # UMask=0077: the recording is not world- (or group-) readable.
    rrd = box.path("/var/lib/dpccs/cloud.rrd")
    assert stat.S_IMODE(rrd.stat().st_mode) & 0o077 == 0, oct(rrd.stat().st_mode)


def test_edge_is_active_only_once_the_drive_answers(box: SystemdBox, drive: Path) -> None:
    # The drive fixture made the pty already: take it away until the daemon waits.
    link = box.path(TTY)
    target = os.readlink(link)
    link.unlink()
    box.systemctl("start", "--no-block", EDGE)
    state = until(box, EDGE, lambda s: "waiting for the drive" in s.status_text, "its STATUS=")
    assert state.active == "activating" and state.main_pid > 0, state
    link.symlink_to(target)
    state = until(box, EDGE, running, "READY=1")
    assert state.status_text and "waiting for the drive" not in state.status_text
    # Commands reach the drive through SupplementaryGroups=dialout.
    until(box, EDGE, lambda s: _rows(drive) != [], "commands at the drive")
    counter = box.path("/var/lib/dpccs/edge-counter")
    until(box, EDGE, lambda s: counter.exists(), "the counter file")
    assert stat.S_IMODE(counter.stat().st_mode) & 0o077 == 0


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


# ---------------------------------------------------------------------- the sandbox


@pytest.mark.parametrize("unit", [EDGE, CLOUD])
def test_writes_outside_the_allowed_paths_are_refused(
    box: SystemdBox, drive: Path, unit: str
) -> None:
    state = ensure_running(box, unit)
    main = box.host_pid(state.main_pid)
    status = Path(f"/proc/{main}/status").read_text()
    fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
    assert fields["CapEff"].strip() == "0" * 16 and fields["CapBnd"].strip() == "0" * 16
    assert fields["NoNewPrivs"].strip() == "1" and fields["Seccomp"].strip() == "2"

    # In the daemon's own mount namespace, even root cannot write where it may not.
    def write(path: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["nsenter", "-t", str(main), "-m", "sh", "-c", f": > {path}"],
            capture_output=True, text=True, timeout=30, check=False,
        )  # fmt: skip

    for path in ("/etc/dpccs/probe", "/etc/probe", "/opt/probe"):
        refused = write(path)
        assert refused.returncode != 0 and "Read-only file system" in refused.stderr, path
    allowed = write("/var/lib/dpccs/probe")
    assert allowed.returncode == 0, allowed.stderr
    box.path("/var/lib/dpccs/probe").unlink()


# ---------------------------------------------------------------------- restarts


@pytest.mark.parametrize("unit", [EDGE, CLOUD])
def test_the_watchdog_restarts_a_hung_main_process(box: SystemdBox, drive: Path, unit: str) -> None:
    before = ensure_running(box, unit)
    main = box.host_pid(before.main_pid)
    os.kill(main, signal.SIGSTOP)
    # Stopped, the process can neither ping nor die by itself: only the watchdog
    # (its SIGABRT, which systemd follows with SIGCONT) ends it, and the unit restarts.
    after = until(
        box, unit, lambda s: running(s) and s.restarts == before.restarts + 1, "the restart"
    )
    assert after.main_pid != before.main_pid


@pytest.mark.parametrize(("unit", "sig"), [(EDGE, signal.SIGKILL), (CLOUD, signal.SIGSEGV)])
def test_a_crash_is_restarted(box: SystemdBox, drive: Path, unit: str, sig: int) -> None:
    before = ensure_running(box, unit)
    os.kill(box.host_pid(before.main_pid), sig)
    after = until(
        box, unit, lambda s: running(s) and s.restarts == before.restarts + 1, "the restart"
    )
    assert after.main_pid != before.main_pid


@pytest.mark.parametrize("unit", [EDGE, CLOUD])
def test_a_bad_configuration_exits_2_and_is_not_restarted(
    box: SystemdBox, drive: Path, unit: str
) -> None:
    config = box.path(f"/etc/dpccs/{'edge' if unit == EDGE else 'cloud'}.toml")
    good = config.read_text()
    box.systemctl("stop", unit)
    config.write_text(good + "\nno_such_key = 1\n")
    try:
        started = box.systemctl("start", unit, check=False)
        assert started.returncode != 0
        state = box.state(unit)
        # With a restart planned the unit would be activating (auto-restart) now.
        assert (state.active, state.sub, state.exit_status) == ("failed", "failed", 2), state
        assert "no_such_key" in log(box, unit)
    finally:
        config.write_text(good)
        box.systemctl("reset-failed", unit)


# ---------------------------------------------------------------------- stopping


def test_sigterm_ends_in_the_drives_safe_within_the_stop_timeout(
    box: SystemdBox, drive: Path
) -> None:
    ensure_running(box, EDGE)
    box.systemctl("stop", EDGE)
    state = box.state(EDGE)
    # Result=timeout (and SIGKILL) had the daemon overrun TimeoutStopSec=.
    assert (state.active, state.result, state.exit_status) == ("inactive", "success", 0), state
    rows = _rows(drive)
    assert (rows[-1]["kind"], rows[-1]["angle_urad"]) == ("safe", "0"), rows[-3:]
    assert "drive confirmed the safe angle" in log(box, EDGE)


def test_no_call_was_refused_by_the_system_call_filter(box: SystemdBox) -> None:
    # SystemCallErrorNumber=EPERM: a filtered call fails with EPERM instead of killing.
    for unit in (EDGE, CLOUD):
        text = log(box, unit)
        assert text, f"{unit} logged nothing"
        assert "Operation not permitted" not in text and "PermissionError" not in text, text
