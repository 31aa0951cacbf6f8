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
from collections.abc import Coroutine
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cloud_pool.control_api import ControlServer
from cloud_pool.front import Front
from cloud_pool.pool import spawn_context
from common.config import CloudConfig, ConfigError, load_cloud_config
from common.epoch import EpochFileError

if TYPE_CHECKING:
    from telemetry.sink import TelemetrySink

log = logging.getLogger("dpccs-cloud")

EXIT_OK = 0
EXIT_START = 2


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
    await front.stopped.wait()
    await front.shutdown()
    await control.close()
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
