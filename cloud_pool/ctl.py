"""``dpccs-ctl``: operate a running cloud pool through its control socket.

Exit status: 0 done; 1 the pool refused the command (the reason is printed);
2 the command line is wrong or the pool cannot be reached.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import CONTROL_SOCKET

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
#: Seconds to wait for the pool's answer.
TIMEOUT_S = 10.0

_EPILOG = """\
examples:
  dpccs-ctl status                      one line per node: tuples, bind age, mode, delays
  dpccs-ctl status --json               the same figures as one JSON object
  dpccs-ctl set-reference 3 0.25        node 3 holds the ball at 0.25 m
  dpccs-ctl set-mode 3 pid              node 3 stays on its bootstrap PID
  dpccs-ctl set-mode 3 ddpc             node 3 switches to DDPC once it has the data
  dpccs-ctl set-params 3 lambda=0.05 horizon=15
                                        same keys and ranges as [[nodes]] in cloud.toml
  dpccs-ctl drain                       take no new edges, keep serving the bound ones
  dpccs-ctl stop                        goodbye to every edge, then the pool exits

The socket is the pool's [pool] control_socket (default %(default_socket)s);
only the pool's own user (or root) may use it.
"""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dpccs-ctl",
        description="Operate a running DPCCS cloud pool (dpccs-cloud serve).",
        epilog=_EPILOG % {"default_socket": CONTROL_SOCKET},
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--socket",
        type=Path,
        default=Path(os.environ.get("DPCCS_CONTROL_SOCKET", CONTROL_SOCKET)),
        metavar="PATH",
        help="the pool's control socket (default: $DPCCS_CONTROL_SOCKET or %(default)s)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    status = sub.add_parser("status", help="show every node and the workers")
    status.add_argument("--json", action="store_true", help="print the raw JSON object")
    ref = sub.add_parser("set-reference", help="change a node's reference (m)")
    ref.add_argument("node", type=int, help="node id, as in [[nodes]] id")
    ref.add_argument("value", type=float, help="new reference, e.g. 0.25")
    mode = sub.add_parser("set-mode", help="pid: hold the bootstrap PID; ddpc: switch when ready")
    mode.add_argument("node", type=int, help="node id")
    mode.add_argument("mode", choices=("pid", "ddpc"))
    params = sub.add_parser(
        "set-params",
        help="change a node's settings (checked as cloud.toml is)",
        description="Change a node's [[nodes]] settings while it runs. Values are TOML "
        "literals (0.05, 15, true). Changing horizon or columns resizes the DDPC window: "
        "the node collects the missing samples under PID before it switches again.",
    )
    params.add_argument("node", type=int, help="node id")
    params.add_argument("assignments", nargs="+", metavar="KEY=VALUE", help="e.g. lambda=0.05")
    sub.add_parser("drain", help="take no new edges; keep serving the bound ones")
    sub.add_parser("stop", help="shut the pool down cleanly")
    return parser


def _parse_assignment(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"{text!r} is not KEY=VALUE")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise ValueError(f"{key}: {value!r} is not a TOML value (number, true, false)") from None
    return key.strip(), parsed


def request(path: Path, payload: dict[str, Any], timeout: float = TIMEOUT_S) -> dict[str, Any]:
    """Send one request to the pool and return its response object.

    Raises
    ------
    OSError
        The socket cannot be reached (absent, refused, permission, timeout).
    ValueError
        The answer is not a JSON object.
    """
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(os.fspath(path))
        sock.sendall(json.dumps(payload).encode() + b"\n")
        chunks: list[bytes] = []
        while not chunks or not chunks[-1].endswith(b"\n"):
            chunk = sock.recv(1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
    answer = json.loads(b"".join(chunks))
    if not isinstance(answer, dict):
        raise ValueError("the pool's answer is not a JSON object")
    return answer


def _fmt(value: object, unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}{unit}"
    return f"{value}{unit}"


def format_status(status: dict[str, Any]) -> str:
    """The human-readable ``status``."""
    lines = [
        f"pool on {status.get('listen')}, up {_fmt(status.get('uptime_s'), ' s')}, "
        f"{status.get('binds')} bound, draining {str(status.get('draining')).lower()}",
    ]
    for w in status.get("workers", []):
        state = f"pid {w['pid']}" if w["alive"] else "restarting"
        lines.append(f"worker {w['index']}: {state}, restarts {w['restarts']}, nodes {w['nodes']}")
    drops = {k: v for k, v in status.get("drops", {}).items() if v}
    lines.append("drops: " + (", ".join(f"{k} {v}" for k, v in drops.items()) or "none"))
    header = (
        f"{'node':>5} {'mapped':>21} {'internal':>21} {'age s':>7} {'mode':>5} "
        f"{'N':>3} {'j':>4} {'lambda':>7} {'data':>9} {'delay ms':>8} {'cloud ms':>8} "
        f"{'loss':>6} {'skipped':>7} {'late':>5}"
    )
    lines.append(header)
    for n in status.get("nodes", []):
        lines.append(
            f"{n['node']:>5} {_fmt(n['mapped']):>21} {_fmt(n['internal']):>21} "
            f"{_fmt(n['bind_age_s']):>7} {n['mode']:>5} {n['N']:>3} {n['j']:>4} "
            f"{_fmt(n['lambda']):>7} {n['collected']:>4}/{n['needed']:<4} "
            f"{_fmt(n['edge_delay_ms']):>8} {_fmt(n['cloud_ms']):>8} "
            f"{_fmt(n['loss_ratio']):>6} {n['skipped']:>7} {n['late']:>5}"
        )
        if n.get("N") != n.get("N_design", n.get("N")) or n.get("policy_rejects"):
            lines.append(
                f"{'':>5} horizon: {n.get('horizon_reason')}; policy rejects "
                f"{n.get('policy_rejects', 0)} (edge: {n.get('edge_policy')})"
            )
    return "\n".join(lines)


def _payload(args: argparse.Namespace) -> dict[str, Any]:
    if args.command == "set-reference":
        return {"cmd": "set-reference", "node": args.node, "value": args.value}
    if args.command == "set-mode":
        return {"cmd": "set-mode", "node": args.node, "mode": args.mode}
    if args.command == "set-params":
        params = dict(_parse_assignment(a) for a in args.assignments)
        return {"cmd": "set-params", "node": args.node, "params": params}
    return {"cmd": args.command}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs-ctl``; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        payload = _payload(args)
    except ValueError as err:
        parser.error(str(err))
    try:
        answer = request(args.socket, payload)
    except FileNotFoundError:
        print(
            f"dpccs-ctl: no control socket at {args.socket}: is dpccs-cloud running? "
            "(--socket PATH to use another)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    except (OSError, ValueError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        print(f"dpccs-ctl: cannot talk to the pool at {args.socket}: {reason}", file=sys.stderr)
        return EXIT_USAGE
    if not answer.get("ok"):
        print(f"dpccs-ctl: {args.command} refused: {answer.get('error')}", file=sys.stderr)
        return EXIT_REFUSED
    result = answer.get("result")
    if args.command == "status" and not args.json:
        text = format_status(result if isinstance(result, dict) else {})
    else:
        text = json.dumps(result, indent=None if args.command != "status" else 2)
    try:
        print(text, flush=True)
    except BrokenPipeError:  # piped into head: the reader has all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
