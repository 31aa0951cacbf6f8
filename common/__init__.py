"""Stdlib-only code shared by the edge daemon and the cloud pool.

All of it is pure and sans-I/O (bytes and ``now`` go in, typed events and bytes
come out; nothing opens a socket, reads a clock or sleeps) except
:mod:`common.notify`, the sd_notify(3) client both daemons' event loops use.
"""
