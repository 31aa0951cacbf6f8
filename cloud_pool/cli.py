"""``dpccs-cloud``: run the cloud worker pool.

::

    dpccs-cloud serve --config cloud.toml [--workers N] [--rrd FILE]
                      [--rerun-connect URL] [--rerun-serve]

Start-up problems (a configuration error, a port or control socket in use) are
refused with one line naming the file, key and reason, and exit status 2.
SIGHUP reloads the configuration file: the nodes' settable keys (those
``dpccs-ctl set-params`` takes) change live, one line ``dpccs-cloud: reload:
applied ...`` names them; every other changed key is named in one warning line
and needs a restart; a file that does not load is reported, the running
configuration kept. SIGTERM or SIGINT (or ``dpccs-ctl stop``) shuts down cleanly: a GOODBYE to every
bound edge, telemetry flushed, workers joined, exit status 0. With telemetry, the
last line on stderr is ``dpccs-cloud: telemetry summary {...}``: the sink's final
counters as JSON (:class:`telemetry.sink.SinkStats`, drops per output included).

Once serving, one line goes to stderr:
``dpccs-cloud: serving <n> nodes on <host>:<port> with <w> workers; control socket <path>``.
Under systemd (``Type=notify``, ``WatchdogSec=``) the pool then sends ``READY=1``,
pings the watchdog from its event loop (a stuck loop is restarted) and keeps
``STATUS=`` current (:class:`~common.notify.Notifier`); from a shell nothing changes.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import os
import signal
import sys
from collections.abc import Callable, Coroutine
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cloud_pool.control_api import ControlServer
from cloud_pool.front import Front
from cloud_pool.pool import spawn_context
from common.config import CloudConfig, ConfigError, load_cloud_config
from common.epoch import EpochFileError
from common.notify import Notifier

if TYPE_CHECKING:
    from telemetry.sink import TelemetrySink

log = logging.getLogger("dpccs-cloud")

EXIT_OK = 0
EXIT_START = 2
#: How often STATUS= is refreshed under systemd (s).
STATUS_INTERVAL_S = 5.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dpccs-cloud",
        description="The DPCCS cloud pool: one UDP front, one DDPC controller per edge node, "
        "spread over worker processes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    serve = sub.add_parser(
        "serve",
        help="serve the edge nodes listed in a configuration file",
        description="Serve the edge nodes of CONFIG until SIGTERM, SIGINT or 'dpccs-ctl stop'. "
        "SIGHUP reloads CONFIG: the nodes' settable keys change live, other changes are "
        "logged as needing a restart (docs/cloud.md).",
    )
    serve.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="cloud.toml (see docs/cloud.md)"
    )
    serve.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="worker processes (default: [pool] workers, 0 there = one per CPU)",
    )
    serve.add_argument(
        "--rrd", type=Path, metavar="FILE", help="write a Rerun recording (default: [telemetry])"
    )
    serve.add_argument(
        "--rerun-connect", metavar="URL", help="stream to a Rerun viewer, e.g. "
        "rerun+http://127.0.0.1:9876/proxy",
    )  # fmt: skip
    serve.add_argument(
        "--rerun-serve", action="store_true", help="serve the recording to Rerun viewers"
    )
    serve.add_argument(
        "--log-level",
        default="WARNING",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="(default: %(default)s)",
    )
    return parser


def _cpus() -> int:
    """CPUs this process may run on (its affinity, not the machine's total)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _telemetry(config: CloudConfig, args: argparse.Namespace) -> TelemetrySink | None:
    t = config.telemetry
    rrd = args.rrd if args.rrd is not None else t.recording
    url = args.rerun_connect if args.rerun_connect is not None else t.connect_url
    serve = bool(args.rerun_serve or t.serve)
    if rrd is None and url is None and not serve:
        return None
    from telemetry.sink import SinkConfig, TelemetrySink

    periods = {n.sample_period_s for n in config.nodes}
    sink_config = SinkConfig.new(
        rrd_path=rrd,
        connect_url=url,
        serve=serve,
        node_ids=tuple(n.id for n in config.nodes),
        sample_period_s=min(periods),
    )
    return TelemetrySink(sink_config)


class _ServiceManager:
    """The serving pool's side of sd_notify: READY, WATCHDOG and STATUS from the event loop.

    The pings are loop callbacks, so they stop when the loop is stuck and systemd
    restarts the service. Outside systemd the notifier is disabled and nothing is
    scheduled.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, front: Front, notifier: Notifier) -> None:
        self._loop = loop
        self._front = front
        self._notifier = notifier
        self._timers: list[asyncio.TimerHandle] = []

    def ready(self) -> None:
        if not self._notifier.enabled:
            return
        self._notifier.ready(self._status_text())
        interval = self._notifier.watchdog_interval_s
        if interval is not None:
            # A quarter of WATCHDOG_USEC: two pings may be lost before systemd gives up.
            self._every(interval / 4, self._notifier.watchdog)
        self._every(STATUS_INTERVAL_S, lambda: self._notifier.status(self._status_text()))

    def _every(self, period_s: float, action: Callable[[], None]) -> None:
        def fire() -> None:
            action()
            self._timers[index] = self._loop.call_later(period_s, fire)

        index = len(self._timers)
        self._timers.append(self._loop.call_later(period_s, fire))

    def _status_text(self) -> str:
        front = self._front
        sup = front.supervisor
        alive = sum(sup.alive(i) for i in range(sup.workers))
        return (
            f"serving {len(front.config.nodes)} nodes, {len(front.core.endpoint.table)} bound, "
            f"{alive}/{sup.workers} workers alive"
        )

    def stopping(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self._notifier.stopping("stopping: goodbye to the edges, workers joined")

    def close(self) -> None:
        self._notifier.close()


async def _serve(config: CloudConfig, args: argparse.Namespace, workers: int) -> int:
    try:
        sink = _telemetry(config, args)
    except Exception as err:  # Rerun's own errors (bad path, port in use) have no common type
        print(f"dpccs-cloud: error: telemetry: {err}", file=sys.stderr)
        return EXIT_START
    try:
        front = Front(config, workers=workers, telemetry=sink)
    except EpochFileError as err:
        print(f"dpccs-cloud: error: {err}", file=sys.stderr)
        if sink is not None:
            sink.close()
        return EXIT_START
    try:
        await front.start(spawn_context())
    except OSError as err:
        listen = config.listen
        print(
            f"dpccs-cloud: error: cannot listen on {listen.host}:{listen.port}: {err.strerror}",
            file=sys.stderr,
        )
        if sink is not None:
            sink.close()
        return EXIT_START
    control = ControlServer(config.pool.control_socket, front, front.schedule_flush)
    try:
        await control.start()
    except OSError as err:
        print(f"dpccs-cloud: error: control socket: {err}", file=sys.stderr)
        await front.shutdown()
        if sink is not None:
            sink.close()
        return EXIT_START
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, front.request_stop)
    loop.add_signal_handler(signal.SIGHUP, _reload, front, args.config)
    host, port = front.address
    print(
        f"dpccs-cloud: serving {len(config.nodes)} nodes on {host}:{port} with {workers} "
        f"workers; control socket {config.pool.control_socket}",
        file=sys.stderr,
        flush=True,
    )
    manager = _ServiceManager(loop, front, Notifier())
    manager.ready()
    await front.stopped.wait()
    manager.stopping()
    await front.shutdown()
    await control.close()
    manager.close()
    if sink is not None:
        # One line an operator (or a test) can read the telemetry losses from.
        stats = dataclasses.asdict(sink.close())
        print(f"dpccs-cloud: telemetry summary {json.dumps(stats)}", file=sys.stderr, flush=True)
    return EXIT_OK


def _reload(front: Front, path: Path) -> None:
    """SIGHUP: read the configuration file again; apply the nodes' settable keys."""
    try:
        new = load_cloud_config(path)
    except ConfigError as err:
        log.error("reload: %s; keeping the running configuration", err)
        return
    try:
        plan = front.reload(new)
    except Exception:  # a bug of ours: report it, keep serving
        log.exception("reload failed; the running configuration is kept")
        return
    if plan.not_applied:
        log.warning("reload: not applied, restart to change: %s", ", ".join(plan.not_applied))
    applied = ", ".join(plan.applied) or "nothing (no live key changed)"
    print(f"dpccs-cloud: reload: applied {applied}", file=sys.stderr, flush=True)


def _run(coro: Coroutine[Any, Any, int]) -> int:
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return int(uvloop.run(coro))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dpccs-cloud``; returns the exit status."""
    args = _parser().parse_args(argv)
    # SIGHUP means reload once serving; until then (and in the workers) it must not kill.
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    logging.basicConfig(level=args.log_level, format="dpccs-cloud: %(levelname)s: %(message)s")
    try:
        config = load_cloud_config(args.config)
    except ConfigError as err:
        print(f"dpccs-cloud: error: {err}", file=sys.stderr)
        return EXIT_START
    if args.workers is not None:
        if not 1 <= args.workers <= 1024:
            print(f"dpccs-cloud: error: --workers {args.workers}: allowed 1..1024", file=sys.stderr)
            return EXIT_START
        config = replace(config, pool=replace(config.pool, workers=args.workers))
    workers = config.pool.workers or _cpus()
    workers = min(workers, len(config.nodes))
    return _run(_serve(config, args, workers))


if __name__ == "__main__":
    sys.exit(main())
