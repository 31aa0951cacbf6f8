"""WAN and NAT emulation: per-direction impairments, a NAPT, named profiles, the relay.

* :mod:`lab.wan.impairments`: what one direction does to a packet (outage, loss,
  delay, order, duplication), and its counters.
* :mod:`lab.wan.napt`: the address translation a home or carrier NAT does.
* :mod:`lab.wan.profiles`: the paper's delay table and harsher links as named
  profiles, and the reader of profile files.
* :mod:`lab.wan.relay`: the asyncio relay that puts the three between real UDP
  sockets (``dpccs-wan``).

The first three are sans-I/O (``now`` passed in, random draws from a seeded
:class:`random.Random`); all four are stdlib only. ``docs/wan.md`` is the guide.
"""
