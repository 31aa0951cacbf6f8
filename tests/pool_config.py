"""Write cloud pool configurations (with their key files) for the pool's tests."""

from __future__ import annotations

import os
import socket
from pathlib import Path


def free_udp_port() -> int:
    """A UDP port nobody listens on now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def write_config(
    directory: Path,
    node_ids: list[int],
    *,
    port: int | None = None,
    workers: int = 2,
    lifetime_s: float = 130.0,
    retention_s: float = 3600.0,
    horizon: int = 20,
    columns: int = 100,
    lam: float = 0.01,
    dither: float = 0.01,
    references: dict[int, float] | None = None,
) -> Path:
    """A cloud.toml in ``directory`` serving ``node_ids`` on loopback; its path.

    Key ids are node id + 1000 so that a mix-up of the two shows. The defaults
    are the loop the issue's tests run: N = 20, j = 100 (2N + j - 1 = 139
    samples, 2.8 s of PID at 50 Hz), lambda = 0.01, a 0.01 rad PRBS dither.
    """
    keys = directory / "keys"
    keys.mkdir(exist_ok=True)
    port = free_udp_port() if port is None else port
    refs = references or {}
    lines = [
        "[listen]",
        'host = "127.0.0.1"',
        f"port = {port}",
        "[pool]",
        f"workers = {workers}",
        f"silent_node_retention_s = {retention_s}",
        f'control_socket = "{directory / "run" / "cloud.sock"}"',
        "[bind]",
        f"lifetime_s = {lifetime_s}",
        "[telemetry]",
        'recording = ""',
    ]
    for node in node_ids:
        key = keys / f"node-{node}.key"
        if not key.exists():
            key.write_text(os.urandom(32).hex() + "\n")
            key.chmod(0o600)
        lines += [
            "[[nodes]]",
            f"id = {node}",
            f"key_id = {node + 1000}",
            f'key_file = "{key}"',
            f"horizon = {horizon}",
            f"columns = {columns}",
            f"lambda = {lam}",
            f"dither_rad = {dither}",
            "u_min_rad = -0.8",
            "u_max_rad = 0.8",
            f"reference_m = {refs.get(node, 0.2)}",
        ]
    path = directory / "cloud.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
