"""``dpccs-edge``: the command line of the edge daemon.

SIGHUP reloads the configuration file (:meth:`edge_daemon.daemon.EdgeDaemon.reload`).

Exit status: 0 after a clean stop (SIGTERM, SIGINT) or a passing ``--check``;
1 if the daemon cannot start (cloud address, socket, counter file); 2 for an
unusable configuration or command line. Errors are one line on stderr, no
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from edge_daemon.eventloop import EVENT_LOOPS, keep_openssl_out, resolve

if TYPE_CHECKING:
    from common.config import EdgeConfig

_PROG = "dpccs-edge"
# syslog priorities, which journald reads from a "<N>" prefix on each stderr line.
_PRIORITY = {
    logging.DEBUG: 7,
    logging.INFO: 6,
    logging.WARNING: 4,
    logging.ERROR: 3,
    logging.CRITICAL: 2,
}


class _JournalFormatter(logging.Formatter):
    """``<priority>message``: journald keeps the level and adds the time itself."""

    def format(self, record: logging.LogRecord) -> str:
        return f"<{_PRIORITY.get(record.levelno, 6)}>{super().format(record)}"


def _setup_logging(level: str, stats_log: logging.Logger) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):  # set by systemd when stderr goes to the journal
        handler.setFormatter(_JournalFormatter("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(level.upper())
    stats_log.setLevel(logging.INFO)


def _seconds(text: str) -> float:
    value = float(text)
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0, got {text}")
    return value


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's own layout, fitted to the terminal without :mod:`shutil`.

    argparse sizes its formatter with ``shutil.get_terminal_size``, for every
    argument added, and shutil imports bz2, lzma and zlib, which would stay
    resident (about 0.4 MB) in a daemon that never prints help again.
    """

    def __init__(self, prog: str) -> None:
        super().__init__(prog, width=self._columns() - 2)  # argparse's margin

    @staticmethod
    def _columns() -> int:
        # What shutil.get_terminal_size().columns answers: COLUMNS, the terminal, or 80.
        with contextlib.suppress(KeyError, ValueError):
            return int(os.environ["COLUMNS"])
        try:
            return os.get_terminal_size(sys.__stdout__.fileno()).columns or 80  # type: ignore[union-attr]
        except (AttributeError, ValueError, OSError):  # no stdout, or not a terminal
            return 80


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=_PROG,
        formatter_class=_HelpFormatter,
        description="DPCCS edge daemon: reads the ball position from the servo drive over "
        "RS232 every sample period, applies the cloud's delay-compensated control "
        "sequence (or the local fallback PID when the cloud is silent), and reports "
        "each sample to the cloud over UDP. Runs under systemd (Type=notify, watchdog) "
        "or from a shell. See docs/edge.md.",
        epilog="Signals: SIGTERM/SIGINT stop safely (SAFE to the drive, GOODBYE to the cloud, "
        "exit 0); SIGHUP reloads the configuration ([fallback] live, other changes are "
        "logged as needing a restart); SIGUSR1 logs one 'stats {json}' line. Try it "
        "against the fake drive: "
        "docs/edge.md, 'Running it by hand'.",
    )
    p.add_argument(
        "--config",
        type=Path,
        required=True,
        metavar="FILE",
        help="edge configuration (TOML), e.g. /etc/dpccs/edge.toml; keys in "
        "docs/configuration.md, example in examples/edge.toml",
    )
    p.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        default="info",
        help="least severe messages logged to stderr (default: info; nothing is logged per tick)",
    )
    p.add_argument(
        "--event-loop",
        choices=EVENT_LOOPS,
        default="auto",
        help="auto (default): uvloop if installed, else asyncio's own loop; asyncio "
        "keeps OpenSSL out of the process: 7 MB less memory than uvloop (docs/edge.md)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="only load and check the configuration and its key file, print a summary, "
        "exit 0 (the cloud's name is not resolved, the port not opened)",
    )
    p.add_argument(
        "--diagnostic-stall",
        type=_seconds,
        default=0.0,
        metavar="SECONDS",
        help="diagnostic: on SIGUSR2, block the control loop for SECONDS, so the watchdog "
        "pings stop and systemd restarts the service (default 0: SIGUSR2 is ignored)",
    )
    return p


def _summary(path: Path, config: EdgeConfig) -> str:
    serial, actuator = config.serial, config.actuator
    silence = config.compensator.silence_limit_s
    return (
        f"{path}: OK: node {config.node_id} (key {config.key_id}) -> cloud "
        f"{config.cloud.host}:{config.cloud.port}; drive {serial.port} at "
        f"{serial.baudrate} {serial.bytesize}{serial.parity}{serial.stopbits}; "
        f"Ts {config.sample_period_s * 1e3:g} ms; compensator {config.compensator.policy.value}, "
        f"silence limit {'sequence length' if silence is None else f'{silence:g} s'}; "
        f"limits [{actuator.min_rad:g}, {actuator.max_rad:g}] rad, safe {actuator.safe_rad:g} rad"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dpccs-edge``; returns the exit status."""
    args = _parser().parse_args(argv)
    # SIGHUP means reload once the loop runs; until then it must not kill the daemon.
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    if resolve(args.event_loop) == "asyncio":
        keep_openssl_out()
    # Imported only now: the protocol imports hmac, and asyncio imports ssl.
    from common.config import ConfigError, load_edge_config
    from edge_daemon.daemon import StartupError, run, stats_log

    try:
        config = load_edge_config(args.config)
    except ConfigError as exc:
        print(f"{_PROG}: error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        print(_summary(args.config, config))
        return 0
    _setup_logging(args.log_level, stats_log)
    try:
        return run(
            config,
            event_loop=args.event_loop,
            diagnostic_stall_s=args.diagnostic_stall,
            reload_config=lambda: load_edge_config(args.config),
        )
    except StartupError as exc:
        logging.getLogger("dpccs.edge").error("%s: cannot start: %s", _PROG, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
