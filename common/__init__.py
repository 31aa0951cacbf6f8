"""Pure, stdlib-only, sans-I/O core shared by the edge daemon and the cloud pool.

Nothing in this package opens a socket, reads a clock or sleeps: bytes and
``now`` go in, typed events and bytes come out.
"""
