"""The one base class of the project's local errors (stdlib only: the edge uses it).

Three kinds of failure, three treatments (``docs/architecture.md``, "Errors"):

* **bad local input** (a configuration, key or plant file, an operator command,
  a command-line argument, a socket or device that cannot be opened at start)
  raises a subclass of :class:`DpccsError` whose message names what is at
  fault and what is allowed, and the caller reports it to the person who can
  fix it (an exit status, an error response);
* **bad input from the other side** (a datagram, a batch from another
  process) never raises into the loop: it is dropped and counted
  (``common.protocol.Drop`` and the counters built on it);
* **our own bug** is neither: an assertion or an unexpected exception, which
  is logged with its traceback and never dressed up as one of the above.

Each module keeps its own exception class (``ConfigError``, ``CommandError``,
``IpcError``, ``StartupError``, ``UplinkError``, ``RunError``), derived from
:class:`DpccsError` and, where callers catch it so today, from
:class:`ValueError` or :class:`RuntimeError` as well.
"""

from __future__ import annotations


class DpccsError(Exception):
    """A local error the user can fix; the message says what and why, in one line.

    Catch it where a program meets its user (a command-line entry point, the
    operator socket); catch the module's own subclass where only that failure
    is expected.
    """
