"""The lab: what stands in for the world around the product, and the runs that use it.

Plant simulators (:mod:`lab.plant`), the WAN + NAPT emulator (:mod:`lab.wan`),
the fake drive, fake edges and fake cloud, the demo and the paper's experiments,
and the run harness (:mod:`lab.harness`) that they, the tests and the benchmarks
share. The product (``common``, ``edge_daemon``, ``cloud_pool``, ``telemetry``)
imports nothing from here (docs/architecture.md; ``tests/test_layering.py``).
"""
