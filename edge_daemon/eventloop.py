"""Which event loop the edge daemon runs on, and what asyncio's own loop keeps out of it.

``auto`` takes uvloop when it is installed (its loop machinery is C, not
Python), else asyncio's own loop. The two differ in memory through OpenSSL:
uvloop imports :mod:`ssl` whether TLS is used or not, which maps libssl and
libcrypto (about 4 MB resident once initialised), and :mod:`hmac` maps
libcrypto again through ``_hashlib``. The daemon speaks no TLS, and HMAC-SHA256 needs no
OpenSSL, so on asyncio's loop :func:`keep_openssl_out` makes both imports fail
before anything asks for them: asyncio was written for Pythons built without
ssl, and :mod:`hashlib` falls back to the interpreter's own SHA-256, on which
:class:`common.protocol.TagKey` computes the same HMAC tags (still compared with
the constant-time :func:`hmac.compare_digest`). ``docs/edge.md`` (Footprint)
has the figures.

Only the daemon's process entry (:func:`edge_daemon.cli.main`) calls it: the
effect is process-wide and lasts.
"""

from __future__ import annotations

import importlib.util
import sys

#: ``--event-loop`` choices: uvloop if installed (``auto``), or the one named.
EVENT_LOOPS = ("auto", "uvloop", "asyncio")
#: Modules that load OpenSSL and that the daemon does without on asyncio's loop.
OPENSSL_MODULES = ("ssl", "_ssl", "_hashlib")


def resolve(choice: str) -> str:
    """The loop ``choice`` (one of :data:`EVENT_LOOPS`) stands for: ``uvloop`` or ``asyncio``.

    ``auto`` looks for uvloop without importing it, so that the decision can be
    taken before anything imports :mod:`ssl`.
    """
    if choice not in EVENT_LOOPS:
        raise ValueError(f"event loop {choice!r} not one of {EVENT_LOOPS}")
    if choice != "auto":
        return choice
    return "uvloop" if importlib.util.find_spec("uvloop") is not None else "asyncio"


def keep_openssl_out() -> bool:
    """Make :data:`OPENSSL_MODULES` unimportable in this process, for asyncio's loop.

    Returns
    -------
    bool
        True if it did; False if one of them, :mod:`hashlib` or :mod:`hmac`
        (which bind ``_hashlib`` when imported) was imported or blocked
        already, in which case nothing is changed.
    """
    if any(name in sys.modules for name in (*OPENSSL_MODULES, "hashlib", "hmac")):
        return False
    for name in OPENSSL_MODULES:
        # A None entry is the import system's "not available": the import raises ImportError.
        sys.modules[name] = None  # type: ignore[assignment]
    return True
