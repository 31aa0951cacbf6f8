"""The counter epoch of a daemon's run, persisted so that it grows across restarts.

Both daemons seal every datagram with a counter whose high 32 bits are the
epoch of the process (:mod:`common.replay`); the peer's replay window drops a
restarted process whose epoch is not above the old one's. The wall clock alone
does not do: a restart within the same second, or after the clock stepped
back (NTP, a board without a real-time clock), repeats or lowers it. So the
epoch is ``max(stored + 1, wall clock)`` (:func:`next_epoch`, pure), stored
through (temporary file, fsync, rename, fsync of the directory) before the
first datagram (:func:`advance_epoch_file`): the edge's ``session.counter_file``,
the pool's ``pool.counter_file``.
"""

from __future__ import annotations

import os
from pathlib import Path

from common.replay import EPOCH_MAX


class EpochFileError(Exception):
    """The epoch file cannot be used; the message is one line naming the file, key and why."""


def next_epoch(stored: int | None, wall_s: float) -> int:
    """This run's epoch: above the stored one (if any), and at least the wall clock.

    Parameters
    ----------
    stored
        The previous run's epoch, ``None`` on the first start (or without a file).
    wall_s
        The wall clock now, in seconds.

    Raises
    ------
    ValueError
        The epoch would exceed :data:`common.replay.EPOCH_MAX`.
    """
    epoch = max(int(wall_s), -1 if stored is None else stored + 1)
    if epoch > EPOCH_MAX:
        raise ValueError(f"epoch {epoch} beyond {EPOCH_MAX}")
    return epoch


def advance_epoch_file(path: Path | None, wall_s: float, key: str) -> int:
    """Read the stored epoch, store and return the next (:func:`next_epoch`).

    Parameters
    ----------
    path
        The epoch file; ``None``: not persisted, the wall clock's whole seconds.
    wall_s
        The wall clock now, in seconds.
    key
        The configuration key naming the file, for the error messages.

    Raises
    ------
    EpochFileError
        The file cannot be read or written, or holds something else than an epoch.
    """
    if path is None:
        return next_epoch(None, wall_s)
    where = f"{path}: {key}"
    try:
        text: str | None = path.read_text(encoding="ascii")
    except FileNotFoundError:
        text = None  # first start
    except (OSError, UnicodeDecodeError) as exc:
        raise EpochFileError(f"{where}: cannot read: {exc}") from None
    stored: int | None = None
    if text is not None:
        try:
            stored = int(text.strip())
        except ValueError:
            stored = -1
        if not 0 <= stored < EPOCH_MAX:
            raise EpochFileError(
                f"{where}: holds {text.strip()[:24]!r}, not an epoch in 0..{EPOCH_MAX - 1}; "
                "remove the file to start again from the wall clock"
            )
    try:
        epoch = next_epoch(stored, wall_s)
    except ValueError as exc:
        raise EpochFileError(f"{where}: {exc}") from None
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, f"{epoch}\n".encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, path)
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)  # the rename itself must survive a power cut
        finally:
            os.close(directory)
    except OSError as exc:
        raise EpochFileError(
            f"{where}: cannot write: {exc.strerror} (the unit's StateDirectory= "
            "provides /var/lib/dpccs; elsewhere create the directory first)"
        ) from None
    return epoch
