"""Recording disk trouble: a disk that fills, a write that fails, a file that hangs.

The full-disk cases run on a real tiny tmpfs, mounted in a private mount
namespace (``unshare -m``) by a child process that runs the sink and copies the
recording out; they need root. The recordings are read back with Rerun's own
reader, which warns when a file has no footer.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import pytest
from pool_config import pool_status, write_config
from rerun.chunk import RrdReader

from lab.harness import console_script
from telemetry import layout
from telemetry.sink import SinkConfig, TelemetrySink

#: Records per batch: one node's 120 ticks, about 100 kB of recording.
BATCH = 120

needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("unshare") is None,
    reason="mounting a tmpfs in a private mount namespace needs root and unshare(1)",
)


def _batches(count: int) -> list[list[Any]]:
    from test_telemetry import exchanges

    out = []
    for i in range(count):
        recs = exchanges(1, random.Random(i))
        out.append(
            [r._replace(k=r.k + i * BATCH, t_ns=r.t_ns + i * BATCH * 20_000_000) for r in recs]
        )
    return out


def _written(sink: TelemetrySink, batches: int) -> None:
    """Wait until the file output has taken ``batches`` batches (written or not)."""
    deadline = time.monotonic() + 30
    while True:
        file = sink.stats().outputs["file"]
        if file.batches_sent + file.batches_dropped >= batches:
            return
        assert time.monotonic() < deadline, file
        time.sleep(0.01)


def _fill(disk: Path, leave_bytes: int) -> None:
    """Fill the file system of ``disk`` until ``leave_bytes`` or fewer are free."""
    with open(disk / "filler", "ab") as f:
        while True:
            fs = os.statvfs(disk)
            free = fs.f_bavail * fs.f_frsize
            if free <= leave_bytes:
                return
            try:
                f.write(b"\0" * min(4096, free - leave_bytes))
                f.flush()
            except OSError:
                return


def _scenario(name: str, disk: Path, out: Path) -> None:
    """Run in the child, on the tmpfs at ``disk``: 3 batches, the disk fills, 2 more."""
    messages: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    logging.getLogger("telemetry").addHandler(Keep())
    thread_errors: list[str] = []
    threading.excepthook = lambda args: thread_errors.append(repr(args.exc_value))
    reserve = 128 * 1024 if name == "fills" else 0
    path = disk / "run.rrd"
    config = SinkConfig.new(rrd_path=path, flush_interval_s=3600.0, disk_reserve_bytes=reserve)
    sink = TelemetrySink(config)
    batches = _batches(5)
    for i, batch in enumerate(batches):
        if i == 3:
            # Less than the reserve the sink keeps, more than the footer needs.
            _fill(disk, leave_bytes=320 * 1024 if name == "fills" else 0)
        for rec in batch:
            sink.submit(rec)
        sink.flush()
        _written(sink, i + 2)  # the first blueprint counts as a batch
    stats = sink.close()
    shutil.copy(path, out / "run.rrd")
    result = {
        "write_errors": stats.outputs["file"].write_errors,
        "error": stats.outputs["file"].error,
        "records_dropped": stats.outputs["file"].records_dropped,
        "logged": stats.logged,
        "messages": messages,
        "thread_errors": thread_errors,
    }
    (out / "result.json").write_text(json.dumps(result))


def _run_on_tmpfs(tmp_path: Path, name: str) -> dict[str, Any]:
    disk = tmp_path / "disk"
    disk.mkdir()
    script = (
        f"mount -t tmpfs -o size=2m dpccs-test {disk} && "
        f"exec {sys.executable} {__file__} {name} {disk} {tmp_path}"
    )
    done = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    result: dict[str, Any] = json.loads((tmp_path / "result.json").read_text())
    return result


def _read(path: Path) -> tuple[list[int], list[str]]:
    """The ``k`` of node 1's output rows, and Rerun's warnings while reading."""
    from test_telemetry import read_back

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rows, _ = read_back(path)
    output = rows.get(layout.node_path(1, layout.OUTPUT))
    return ([] if output is None else sorted(output.k)), [str(w.message) for w in caught]


@needs_root
def test_a_disk_that_fills_ends_the_recording_complete_and_counts_the_rest(
    tmp_path: Path,
) -> None:
    result = _run_on_tmpfs(tmp_path, "fills")
    assert result["write_errors"] == 2, result
    assert result["error"].startswith("disk nearly full"), result
    assert result["records_dropped"] == 2 * BATCH and result["logged"] == 5 * BATCH
    assert len([m for m in result["messages"] if "stopped" in m]) == 1, result["messages"]
    assert result["thread_errors"] == []
    ks, warned = _read(tmp_path / "run.rrd")
    assert not [w for w in warned if "footer" in w], warned
    assert ks == list(range(3 * BATCH))


@needs_root
def test_a_failed_write_is_counted_and_logged_once(tmp_path: Path) -> None:
    result = _run_on_tmpfs(tmp_path, "fails")
    assert result["write_errors"] == 2, result
    assert result["error"].startswith("write failed"), result
    assert len([m for m in result["messages"] if "stopped" in m]) == 1, result["messages"]
    assert result["thread_errors"] == [], "no traceback out of the output thread"


def test_a_hung_recording_file_does_not_hang_the_pool(tmp_path: Path) -> None:
    # A FIFO nobody reads: opening it blocks like a file on a hung disk.
    fifo = tmp_path / "hung.rrd"
    os.mkfifo(fifo)
    path = write_config(tmp_path, [1], workers=1)
    proc = subprocess.Popen(
        [console_script("dpccs-cloud"), "serve", "--config", str(path), "--rrd", str(fifo)],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    received = bytearray()
    reader: threading.Thread | None = None
    try:
        lines = []
        for line in proc.stderr:  # the error line about the file, then the serving line
            lines.append(line)
            if "serving" in line:
                break
        assert "serving 1 nodes" in lines[-1], lines
        assert any("file output not open" in line for line in lines), lines
        status = pool_status(tmp_path / "run" / "cloud.sock")
        assert status["telemetry"]["outputs"]["file"]["batches_sent"] == 0

        # The disk comes back: the recording is written, and ends with its footer.
        def read() -> None:
            with open(fifo, "rb") as f:
                while chunk := f.read(65536):
                    received.extend(chunk)

        reader = threading.Thread(target=read)
        reader.start()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(30)
    recording = tmp_path / "copy.rrd"
    recording.write_bytes(received)
    _, warned = _read(recording)
    assert not [w for w in warned if "footer" in w], warned
    assert RrdReader(recording).recordings()


if __name__ == "__main__":  # the child of _run_on_tmpfs, inside its mount namespace
    _scenario(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]))
