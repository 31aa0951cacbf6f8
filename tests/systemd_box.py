"""A real systemd (252) as PID 1 in new PID, mount, UTS, IPC and cgroup namespaces.

Used by ``tests/test_systemd_real.py`` (``docs/deploy.md``, "Testing the units
under a real systemd"). What the box shares with the host and what it does not:

- ``unshare --fork --pid --mount --uts --ipc --cgroup --mount-proc``, after the
  launcher moved itself into a cgroup of its own in every hierarchy: the cgroup
  namespace and cgroup file systems mounted afresh inside keep systemd's cgroups
  under that one (a systemd that saw the host's hierarchies would create its
  slices at their roots, outside the sandbox's memory accounting).
- ``SYSTEMD_UNIT_PATH`` is the box's ``/etc/systemd/system`` alone, a tmpfs
  holding only the units under test and empty stand-ins for the targets they
  name: none of the distribution's units (``systemd-tmpfiles-setup.service``
  empties ``/tmp``, journald, udev...) can be pulled in.
- Own tmpfs over ``/run``, ``/tmp``, ``/var/tmp`` and ``/var/lib``; ``/etc`` is an
  overlay with the host's as its lower layer, so the test adds its ``dpccs``
  system user, ``/etc/dpccs`` and the units without touching the host's;
  ``/proc/sys`` is read-only (PID 1 would otherwise raise host-wide limits).
- ``/dev/console`` is a log file (systemd's own log); each unit's output goes to
  a file by a test-only drop-in.
- Network, ``/dev`` (the fake drive's pseudo-terminal) and the rest of the file
  system are the host's. The box is stopped with SIGKILL from outside.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

#: The directory every test file goes to inside the box (a tmpfs).
SHARED = "/run/dpccs-test"
#: Targets the units' dependencies name (``After=``, ``Wants=``, default dependencies).
TARGETS = (
    "sysinit.target",
    "basic.target",
    "shutdown.target",
    "network.target",
    "network-online.target",
    "multi-user.target",
)
BOOT_TARGET = "dpccs-test.target"
REPO = Path(__file__).resolve().parents[1]
#: Where the shipped units expect the installation.
INSTALLED = "/opt/dpccs/venv/bin/"

_BOOT = r"""
set -eu
stage=$1
mount -t tmpfs -o mode=0755 tmpfs /run
mkdir -p {shared}
cp -a "$stage"/. {shared}/
# Fresh cgroup mounts: rooted at this namespace's own cgroup.
mount -t tmpfs -o mode=0755 tmpfs /sys/fs/cgroup
while read -r dir kind opts; do
  mkdir -p /sys/fs/cgroup/"$dir"
  mount -t "$kind" -o "$opts" "$kind" /sys/fs/cgroup/"$dir"
done < {shared}/cgroups
mount --bind /proc/sys /proc/sys
mount -o remount,bind,ro /proc/sys
mkdir -p /run/dpccs-etc/upper /run/dpccs-etc/work
mount -t overlay overlay \
  -o lowerdir=/etc,upperdir=/run/dpccs-etc/upper,workdir=/run/dpccs-etc/work /etc
cat {shared}/passwd >> /etc/passwd
cat {shared}/group >> /etc/group
mkdir -p /etc/dpccs
if [ -d {shared}/dpccs ]; then cp -a {shared}/dpccs/. /etc/dpccs/; fi
mount -t tmpfs -o mode=0755 tmpfs /etc/systemd/system
cp -a {shared}/units/. /etc/systemd/system/
for d in /tmp /var/tmp; do mount -t tmpfs -o mode=1777 tmpfs "$d"; done
mount -t tmpfs -o mode=0755 tmpfs /var/lib
: > {shared}/console.log
mount --bind {shared}/console.log /dev/console
exec env -i container=dpccs-test SYSTEMD_UNIT_PATH=/etc/systemd/system \
  {systemd} --unit={target} --log-target=console --log-level=info --show-status=no
"""

_LAUNCH = r"""
set -e
for dir in "$@"; do echo $$ > "$dir/cgroup.procs"; done
exec unshare --fork --pid --mount --uts --ipc --cgroup --mount-proc --propagation private \
  sh -c "$0" sh "$DPCCS_STAGE"
"""


class BoxUnavailable(Exception):
    """systemd cannot boot here; the message says why."""


@dataclass(frozen=True)
class UnitState:
    """What ``systemctl show`` says of one unit."""

    active: str
    sub: str
    main_pid: int
    restarts: int
    exit_status: int
    result: str
    status_text: str


def _own_cgroups() -> list[tuple[Path, str, str, str]]:
    """Each mounted cgroup hierarchy: (our cgroup there, mount name, fs type, mount options)."""
    paths: dict[str, str] = {}
    for line in Path("/proc/self/cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        paths[controllers] = path
    out = []
    for line in Path("/proc/self/mountinfo").read_text().splitlines():
        left, _, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        fstype, root, mountpoint = tail[0], fields[3], fields[4]
        if not mountpoint.startswith("/sys/fs/cgroup/"):
            continue
        if fstype == "cgroup2":
            key, opts = "", "rw"
        elif fstype == "cgroup":
            names = [o for o in tail[2].split(",") if o not in ("rw", "ro")]
            key, opts = ",".join(names), ",".join(["rw", *names])
            if key not in paths:
                # /proc/self/cgroup orders the controllers of a joint hierarchy its own way.
                key = next((k for k in paths if set(k.split(",")) == set(names)), key)
        else:
            continue
        if key not in paths or not paths[key].startswith(root):
            continue
        here = Path(mountpoint) / paths[key][len(root) :].lstrip("/")
        out.append((here, Path(mountpoint).name, fstype, opts))
    return out


def unit_copy(name: str, program: str, into: Path) -> Path:
    """Copy ``systemd/<name>`` to ``into``, ``ExecStart=`` pointing at this checkout's ``program``.

    Byte-identical but for the program path: the one next to ``sys.executable``.
    Raises :class:`FileNotFoundError` if the checkout is not installed.
    """
    text = (REPO / "systemd" / name).read_text()
    entry = Path(sys.executable).parent / program
    if not os.access(entry, os.X_OK):
        raise FileNotFoundError(f"{entry} missing: install the checkout (pip install -e .)")
    assert text.count(f"ExecStart={INSTALLED}{program} ") == 1, "ExecStart= changed shape"
    copy = into / name
    copy.write_text(text.replace(f"ExecStart={INSTALLED}{program} ", f"ExecStart={entry} "))
    return copy


class SystemdBox:
    """Boot, drive and kill a systemd in namespaces.

    Parameters
    ----------
    stage
        A host directory copied to :data:`SHARED` in the box before systemd
        starts; ``units/`` in it goes to ``/etc/systemd/system``.
    users
        System users to add to the box's ``/etc/passwd``: name -> (uid, gid).
    """

    def __init__(self, stage: Path, users: Mapping[str, tuple[int, int]]) -> None:
        self.stage = stage
        self._users = users
        self._proc: subprocess.Popen[bytes] | None = None
        self._cgroups: list[Path] = []
        # A file, not a pipe: nobody reads a pipe while systemd runs, and a full one blocks it.
        self._boot_log = (stage.parent / f"{stage.name}-boot.log").open("wb")
        self.pid = 0

    # ------------------------------------------------------------------ life

    def boot(self, timeout: float = 30.0) -> None:
        """Start systemd and wait until it runs its target; :class:`BoxUnavailable` if not."""
        systemd = shutil.which("systemd") or "/lib/systemd/systemd"
        for tool in ("unshare", "nsenter", "systemctl"):
            if shutil.which(tool) is None:
                raise BoxUnavailable(f"{tool} not installed")
        if not os.access(systemd, os.X_OK):
            raise BoxUnavailable("systemd not installed (apt-get install systemd)")
        if os.geteuid() != 0:
            raise BoxUnavailable("booting systemd in namespaces needs root")
        units = self.stage / "units"
        units.mkdir(exist_ok=True)
        (units / BOOT_TARGET).write_text("[Unit]\nDescription=DPCCS unit tests\n")
        for target in TARGETS:
            (units / target).write_text(f"[Unit]\nDescription=stand-in for {target}\n")
        (self.stage / "passwd").write_text(
            "".join(f"{n}:x:{u}:{g}::/nonexistent:/usr/sbin/nologin\n" for n, (u, g) in
                    self._users.items())
        )  # fmt: skip
        (self.stage / "group").write_text(
            "".join(f"{n}:x:{g}:\n" for n, (_, g) in self._users.items())
        )
        tag = f"dpccs-systemd-test-{uuid.uuid4().hex[:8]}"
        mounts = []
        for here, name, fstype, opts in _own_cgroups():
            mine = here / tag
            try:
                mine.mkdir()
            except OSError as err:
                self._remove_cgroups()
                raise BoxUnavailable(f"cannot create a cgroup in {here}: {err}") from None
            self._cgroups.append(mine)
            for inherited in ("cpuset.cpus", "cpuset.mems"):
                # A v1 cpuset takes no process before it has CPUs and memory nodes.
                if (here / inherited).exists():
                    (mine / inherited).write_text((here / inherited).read_text())
            mounts.append(f"{name} {fstype} {opts}\n")
        if not any(line.startswith("systemd cgroup ") for line in mounts) and not any(
            " cgroup2 " in line for line in mounts
        ):
            self._remove_cgroups()
            raise BoxUnavailable("no cgroup hierarchy systemd could use is mounted")
        (self.stage / "cgroups").write_text("".join(mounts))
        boot = _BOOT.format(shared=SHARED, systemd=systemd, target=BOOT_TARGET)
        self._proc = subprocess.Popen(
            ["sh", "-c", _LAUNCH, boot, *map(str, self._cgroups)],
            env={"PATH": os.environ.get("PATH", "/usr/sbin:/usr/bin:/sbin:/bin"),
                 "DPCCS_STAGE": str(self.stage)},
            stdin=subprocess.DEVNULL,
            stdout=self._boot_log,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
        deadline = time.monotonic() + timeout
        while True:
            self.pid = self._inner_pid()
            if self.pid and self._running():
                return
            if self._proc.poll() is not None:
                self.kill()
                out = self.console()
                raise BoxUnavailable(f"systemd did not boot: {out.strip() or 'no output'}")
            if time.monotonic() > deadline:
                log = self.console()
                self.kill()
                raise BoxUnavailable(f"systemd did not reach {BOOT_TARGET}:\n{log}")
            time.sleep(0.1)

    def _inner_pid(self) -> int:
        """The host PID of the box's PID 1 (the child of ``unshare``), 0 before it exists."""
        assert self._proc is not None
        try:
            children = Path(f"/proc/{self._proc.pid}/task/{self._proc.pid}/children").read_text()
        except OSError:
            return 0
        for pid in children.split():
            if Path(f"/proc/{pid}/comm").read_text().strip() == "systemd":
                return int(pid)
        return 0

    def _running(self) -> bool:
        done = self.systemctl("is-system-running", check=False)
        return done.stdout.strip() in ("running", "degraded")

    def kill(self) -> None:
        """SIGKILL the box's PID 1 (the kernel kills the rest), then remove its cgroups."""
        if self._proc is None:
            self._boot_log.close()
            self._remove_cgroups()
            return
        if self.pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, 9)
        self._proc.kill()  # unshare itself, if PID 1 never came
        self._proc.wait(timeout=30)
        self._boot_log.close()
        self._proc = None
        self._remove_cgroups()

    def _remove_cgroups(self) -> None:
        # The box's processes are gone; their cgroups empty out a moment later.
        deadline = time.monotonic() + 10.0
        for top in self._cgroups:
            for below in sorted(top.rglob("*"), key=lambda p: len(p.parts), reverse=True):
                if below.is_dir():
                    self._rmdir(below, deadline)
            self._rmdir(top, deadline)
        self._cgroups = []

    @staticmethod
    def _rmdir(path: Path, deadline: float) -> None:
        while True:
            try:
                path.rmdir()
                return
            except FileNotFoundError:
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    # ------------------------------------------------------------------ driving

    def path(self, inside: str) -> Path:
        """A path of the box seen from the host (through its PID 1's root)."""
        return Path(f"/proc/{self.pid}/root") / inside.lstrip("/")

    def nsenter(
        self, *argv: str, check: bool = True, timeout: float = 60.0, pid: int | None = None
    ) -> subprocess.CompletedProcess[str]:
        """Run ``argv`` in the mount and PID namespaces of the box (or of ``pid`` in it)."""
        host_pid = self.pid if pid is None else pid
        return subprocess.run(
            ["nsenter", "-t", str(host_pid), "-m", "-p", *argv],
            capture_output=True, text=True, timeout=timeout, check=check,
        )  # fmt: skip

    def systemctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        """``systemctl`` against the box's manager."""
        return self.nsenter("systemctl", "--no-pager", *args, check=check)

    def state(self, unit: str) -> UnitState:
        """The unit's state now."""
        keys = ("ActiveState", "SubState", "MainPID", "NRestarts", "ExecMainStatus", "Result",
                "StatusText")  # fmt: skip
        out = self.systemctl("show", "-p", ",".join(keys), unit).stdout
        values = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
        return UnitState(
            active=values["ActiveState"],
            sub=values["SubState"],
            main_pid=int(values["MainPID"]),
            restarts=int(values["NRestarts"]),
            exit_status=int(values["ExecMainStatus"]),
            result=values["Result"],
            status_text=values.get("StatusText", ""),
        )

    def host_pid(self, inner: int) -> int:
        """The host PID of the box's process ``inner`` (NSpid maps the two)."""
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                status = (entry / "status").read_text()
            except OSError:
                continue
            for line in status.splitlines():
                if line.startswith("NSpid:"):
                    pids = line.split()[1:]
                    if len(pids) >= 2 and pids[-1] == str(inner) and self._in_box(entry):
                        return int(entry.name)
        raise LookupError(f"no host process for PID {inner} in the box")

    def _in_box(self, proc: Path) -> bool:
        try:
            return os.readlink(proc / "ns" / "pid") == os.readlink(f"/proc/{self.pid}/ns/pid")
        except OSError:
            return False

    def console(self) -> str:
        """systemd's own log so far (and what the launcher printed)."""
        parts = []
        for path in (self.path(f"{SHARED}/console.log"), Path(self._boot_log.name)):
            with contextlib.suppress(OSError, ValueError):
                parts.append(path.read_text(errors="replace"))
        return "\n".join(parts)
