"""Footprint of the edge daemon: resident memory, CPU share at 50 Hz, tick jitter.

Runs the daemon (``python -m edge_daemon.cli``, a subprocess, uvloop when
installed) against ``dpccs-fake-drive`` on a pseudo-terminal and a fake cloud
in this process (real UDP on 127.0.0.1, a PID answering every sample after
``--cloud-delay-ms``), with a fake ``NOTIFY_SOCKET`` and a 2 s watchdog as
under systemd. Once the daemon is READY it runs for ``--duration`` seconds;
then it is stopped with SIGTERM and its exit stats are read. ``--event-loop``
is passed to the daemon (``auto``: uvloop when installed).

* RSS: ``VmRSS`` and ``VmHWM`` (peak) of the daemon from ``/proc/PID/status``
  at the end of the window, in KiB (the target's figure). As extras, PSS (shared
  pages divided among the processes mapping them, e.g. ``libpython``) and USS
  (pages of this process alone) from ``/proc/PID/smaps_rollup``.
* CPU: the daemon's time on a CPU (user and system) from
  ``/proc/PID/schedstat`` (nanoseconds), divided by wall time: the share of
  one core, over each of ``--windows`` equal parts of the run; the figure is
  their median (the host's load moves single windows by several tenths).
* Floor (the baseline, measured in the same run after the daemon stopped, the
  drive still running): a process on the same event loop that does nothing but
  the daemon's two wake-ups a tick (the same timerfd at Ts, and a 3 ms
  ``poll`` inside each callback, as the wait for the drive's answer), for
  ``--floor-s`` seconds. What a wake-up costs moves with the machine's state,
  so the ratio of the daemon's CPU to this floor compares better across runs
  than the percentage does.
* Tick jitter: the daemon's own histogram of tick lateness (wake-up minus
  deadline, 10 µs bins), over the whole run, from its ``stats`` line.

Targets (issue 5): RSS <= 25 MiB, CPU <= 3 % of one core, jitter p99 <= 1 ms.
The figures are printed as measured, target met or not.

``--json`` prints one object with these keys:

``duration_s``, ``period_s``, ``loop``
    The measured window, the sample period, the daemon's event loop.
``rss_kib``, ``hwm_kib``
    Resident and peak resident memory at the end of the window.
``pss_kib``, ``uss_kib``
    Proportional and unique set size at the end of the window.
``cpu_percent``, ``cpu_windows``
    CPU, % of one core: the median over the windows, and each window's.
``floor_cpu_percent``, ``cpu_over_floor``
    The floor's CPU (% of one core; None with ``--floor-s 0``) and the
    daemon's median divided by it.
``jitter_p50_us``, ``jitter_p99_us``, ``jitter_max_us``, ``ticks``, ``skipped``
    Tick lateness quantiles, ticks served and skipped (whole run).
``serial_rtt_p50_us``, ``serial_rtt_p99_us``
    Round trip of the drive frames (request written to REPORT parsed).
``reused``, ``held``
    Ticks that reused an earlier ``y`` or held, for want of a timely REPORT.
``controls_accepted``
    Control sequences the daemon took from the fake cloud (a run with none
    fails: it would measure a loop without its cloud half).
``targets``, ``met``
    ``{"rss_kib": 25600, "cpu_percent": 3.0, "jitter_p99_us": 1000}`` and
    whether each figure is within its target.
``cpus``, ``load_1min``
    The machine: usable CPUs and the load average when the run began.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.pid import Pid, PidParams
from common.protocol import Mode
from edge_daemon.eventloop import EVENT_LOOPS, resolve
from lab.fake_cloud import FakeCloud, PidAnswer
from lab.harness import write_edge_toml, write_key

REPO = Path(__file__).resolve().parents[1]
#: The floor: the daemon's two wake-ups a tick with nothing in them (argv: loop, Ts ns, seconds).
FLOOR_PROGRAM = """
import asyncio, select, sys, time
from pathlib import Path
from edge_daemon.timer import PeriodicTimer

def cpu():
    return int(Path("/proc/self/schedstat").read_text().split()[0])

async def run(period_ns, seconds):
    loop = asyncio.get_running_loop()
    answer = select.poll()  # nothing registered: sleeps the full 3 ms, as for a REPORT
    timer = PeriodicTimer(loop, time.monotonic_ns() + period_ns, period_ns, lambda: answer.poll(3))
    await asyncio.sleep(1.0)
    c0, w0 = cpu(), time.monotonic_ns()
    await asyncio.sleep(seconds)
    c1, w1 = cpu(), time.monotonic_ns()
    timer.close()
    print(100.0 * (c1 - c0) / (w1 - w0))

if sys.argv[1] == "uvloop":
    import uvloop
    uvloop.run(run(int(sys.argv[2]), float(sys.argv[3])))
else:
    asyncio.run(run(int(sys.argv[2]), float(sys.argv[3])))
"""
KEY = bytes(range(32))
TARGETS = {"rss_kib": 25 * 1024, "cpu_percent": 3.0, "jitter_p99_us": 1000}
HORIZON = 10
TS = 0.02


def _cpu_seconds(pid: int) -> float:
    # The scheduler's own account of the time on CPU (ns), not the 10 ms ticks of /proc/PID/stat.
    return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0]) / 1e9


def _memory_kib(pid: int) -> dict[str, int]:
    out = {"USS": 0}
    for name, keys in (("status", ("VmRSS", "VmHWM")), ("smaps_rollup", ("Pss",))):
        for line in Path(f"/proc/{pid}/{name}").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in keys:
                out[key] = int(value.split()[0])
            elif key in ("Private_Clean", "Private_Dirty"):
                out["USS"] += int(value.split()[0])
    return out


def _config(tmp: Path, cloud_port: int, link: Path) -> Path:
    write_key(tmp / "node.key", KEY)
    return write_edge_toml(
        tmp / "edge.toml",
        node_id=1,
        key_id=1,
        key_file="node.key",
        cloud=("127.0.0.1", cloud_port),
        serial_port=link,
        top={"sample_period_s": TS},
        tables={
            "local": {"host": "127.0.0.1"},
            "actuator": {"min_rad": -0.7, "max_rad": 0.7},
            "session": {"counter_file": tmp / "counter"},
        },
    )


async def _wait_ready(notify: socket.socket, daemon: asyncio.subprocess.Process) -> None:
    loop = asyncio.get_running_loop()
    while True:
        message = await asyncio.wait_for(loop.sock_recv(notify, 4096), 30.0)
        if b"READY=1" in message.split(b"\n"):
            return
        if daemon.returncode is not None:
            raise RuntimeError(f"daemon exited with {daemon.returncode} before READY")


async def _floor(event_loop: str, seconds: float) -> float:
    """CPU (% of one core) of :data:`FLOOR_PROGRAM` over ``seconds``."""
    proc = await asyncio.create_subprocess_exec(
        *(sys.executable, "-c", FLOOR_PROGRAM, event_loop, str(round(TS * 1e9)), str(seconds)),
        cwd=REPO,
        stdout=subprocess.PIPE,
    )
    out, _ = await asyncio.wait_for(proc.communicate(), seconds + 30.0)
    if proc.returncode != 0:
        raise RuntimeError(f"floor program exited with {proc.returncode}")
    return float(out)


async def measure(
    duration: float, cloud_delay_s: float, event_loop: str, windows: int = 3, floor_s: float = 10.0
) -> dict[str, object]:
    """Run the daemon for ``duration`` s once READY; the figures (keys: module docstring)."""
    loop = asyncio.get_running_loop()
    load = os.getloadavg()[0]
    cloud = FakeCloud(
        {1: (1, KEY)},
        PidAnswer(Pid(PidParams(u_min=-0.7, u_max=0.7)), 0.2, TS, HORIZON),
        delay_s=cloud_delay_s,
        horizon=HORIZON,
        mode=Mode.PID,
    )
    transport, _ = await loop.create_datagram_endpoint(lambda: cloud, local_addr=("127.0.0.1", 0))
    with tempfile.TemporaryDirectory(prefix="dpccs-fp", dir="/tmp") as name:
        tmp = Path(name)
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        notify.bind(str(tmp / "notify"))
        notify.setblocking(False)
        link = tmp / "tty"
        drive = await asyncio.create_subprocess_exec(
            *(sys.executable, "-m", "lab.fake_drive", "--link", str(link)),
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        daemon: asyncio.subprocess.Process | None = None
        try:
            assert drive.stdout is not None
            await asyncio.wait_for(drive.stdout.readline(), 30.0)  # the path: the pty is up
            config = _config(tmp, transport.get_extra_info("sockname")[1], link)
            env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
            env |= {"NOTIFY_SOCKET": str(tmp / "notify"), "WATCHDOG_USEC": "2000000"}
            daemon = await asyncio.create_subprocess_exec(
                *(sys.executable, "-m", "edge_daemon.cli", "--config", str(config)),
                *("--event-loop", event_loop),
                cwd=REPO,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            await _wait_ready(notify, daemon)
            window_cpu: list[float] = []
            wall0 = time.monotonic()
            for _ in range(windows):
                cpu_a, wall_a = _cpu_seconds(daemon.pid), time.monotonic()
                await asyncio.sleep(duration / windows)  # a measured window, not a synchronisation
                cpu_b, wall_b = _cpu_seconds(daemon.pid), time.monotonic()
                window_cpu.append(100.0 * (cpu_b - cpu_a) / (wall_b - wall_a))
            wall1 = time.monotonic()
            memory = _memory_kib(daemon.pid)
            daemon.send_signal(signal.SIGTERM)
            _, err = await asyncio.wait_for(daemon.communicate(), 30.0)
            if daemon.returncode != 0:
                raise RuntimeError(f"daemon exited with {daemon.returncode}: {err.decode()}")
            loop_name = "uvloop" if resolve(event_loop) == "uvloop" else "asyncio"
            floor = await _floor(loop_name, floor_s) if floor_s > 0 else None
        finally:
            for proc in (daemon, drive):
                if proc is not None and proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            notify.close()
            transport.close()
    (line,) = [ln for ln in err.decode().splitlines() if " stats {" in ln]
    stats = json.loads(line[line.index("{") :])
    jitter, rtt, measured = stats["jitter"], stats["serial_rtt"], stats["measurements"]
    accepted = stats["edge"]["controls_accepted"]
    if not accepted:
        # A daemon that never bound (e.g. a cloud of another protocol version) skips the
        # cloud's half of every tick: its figures would be of another loop.
        raise RuntimeError("the daemon accepted no CONTROL from the fake cloud: not measured")
    cpu_percent = statistics.median(window_cpu)
    result: dict[str, object] = {
        "duration_s": round(wall1 - wall0, 3),
        "period_s": stats["period_s"],
        "loop": stats["loop"],
        "rss_kib": memory["VmRSS"],
        "hwm_kib": memory["VmHWM"],
        "pss_kib": memory["Pss"],
        "uss_kib": memory["USS"],
        "cpu_percent": round(cpu_percent, 2),
        "cpu_windows": [round(c, 2) for c in window_cpu],
        "floor_cpu_percent": None if floor is None else round(floor, 2),
        "cpu_over_floor": None if floor is None else round(cpu_percent / floor, 2),
        "jitter_p50_us": jitter["p50_us"],
        "jitter_p99_us": jitter["p99_us"],
        "jitter_max_us": jitter["max_us"],
        "ticks": stats["ticks"],
        "skipped": stats["skipped"],
        "serial_rtt_p50_us": rtt["p50_us"],
        "serial_rtt_p99_us": rtt["p99_us"],
        "reused": measured["reused"],
        "held": measured["held"],
        "controls_accepted": accepted,
        "targets": TARGETS,
        "met": {
            "rss": memory["VmRSS"] <= TARGETS["rss_kib"],
            "cpu": cpu_percent <= TARGETS["cpu_percent"],
            "jitter": jitter["p99_us"] <= TARGETS["jitter_p99_us"],
        },
        "cpus": len(os.sched_getaffinity(0)),
        "load_1min": load,
    }
    return result


def _report(r: dict[str, object]) -> str:
    met = r["met"]
    assert isinstance(met, dict)

    def verdict(key: str) -> str:
        return "met" if met[key] else "NOT met"

    def ms(us: object) -> str:
        assert isinstance(us, int)
        return f"{us / 1000:.2f} ms"

    rss, hwm, pss, uss = r["rss_kib"], r["hwm_kib"], r["pss_kib"], r["uss_kib"]
    windows = r["cpu_windows"]
    assert isinstance(windows, list)
    floor = (
        "not measured"
        if r["floor_cpu_percent"] is None
        else f"{r['floor_cpu_percent']} % (two empty wake-ups a tick on this machine now); "
        f"daemon / floor {r['cpu_over_floor']}"
    )
    assert isinstance(rss, int) and isinstance(hwm, int)
    assert isinstance(pss, int) and isinstance(uss, int)
    return "\n".join(
        (
            f"edge daemon over {r['duration_s']} s at {1 / float(str(r['period_s'])):g} Hz "
            f"({r['loop']}; {r['cpus']} CPUs, load {r['load_1min']:.2f} at start)",
            f"  RSS          {rss / 1024:.1f} MiB (peak {hwm / 1024:.1f} MiB)"
            f"    target <= 25 MiB: {verdict('rss')}",
            f"               PSS {pss / 1024:.1f} MiB, USS {uss / 1024:.1f} MiB",
            f"  CPU          {r['cpu_percent']} % of one core (median of windows "
            f"{', '.join(map(str, windows))})    target <= 3 %: {verdict('cpu')}",
            f"  floor        {floor}",
            f"  tick jitter  p50 {ms(r['jitter_p50_us'])}, p99 {ms(r['jitter_p99_us'])}, "
            f"max {ms(r['jitter_max_us'])}    target p99 <= 1 ms: {verdict('jitter')}",
            f"  serial rtt   p50 {ms(r['serial_rtt_p50_us'])}, p99 {ms(r['serial_rtt_p99_us'])}",
            f"  ticks {r['ticks']} (skipped {r['skipped']}), y reused {r['reused']}, "
            f"held {r['held']}",
        )
    )


def main() -> int:
    parser = argparse.ArgumentParser(
        description="Footprint of the edge daemon: RSS, CPU share at 50 Hz, tick jitter."
    )
    parser.add_argument("--duration", type=float, default=30.0, help="measured run (s)")
    parser.add_argument(
        "--windows", type=int, default=3, help="CPU windows the run is cut into (median printed)"
    )
    parser.add_argument(
        "--floor-s",
        type=float,
        default=10.0,
        help="seconds of the floor baseline (two empty wake-ups a tick); 0 skips it",
    )
    parser.add_argument(
        "--cloud-delay-ms", type=float, default=20.0, help="delay of each cloud answer"
    )
    parser.add_argument(
        "--event-loop", choices=EVENT_LOOPS, default="auto", help="the daemon's --event-loop"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if args.windows < 1 or args.duration <= 0 or args.floor_s < 0:
        parser.error("need --windows >= 1, --duration > 0 and --floor-s >= 0")
    result = asyncio.run(
        measure(
            args.duration, args.cloud_delay_ms / 1000, args.event_loop, args.windows, args.floor_s
        )
    )
    print(json.dumps(result) if args.json else _report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
