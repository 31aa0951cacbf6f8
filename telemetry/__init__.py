"""Telemetry to Rerun: recordings, live viewer and delay analysis."""
