"""Test-session set-up shared by every test module."""

import os

# The DDPC matrices are small (at most a few hundred rows): a threaded BLAS only
# adds contention on this 2-core machine, where several test processes (pool
# workers, fake edges) run at once. Set before anything imports numpy; child
# processes inherit it. The cloud pool does the same for its workers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
