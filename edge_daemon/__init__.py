"""Edge daemon: the RS232 loop, compensation and the cloud link (no numpy/scipy/rerun)."""
