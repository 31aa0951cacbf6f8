"""``systemd-analyze verify`` passes on both units, with nothing at all on stderr.

The units start ``/opt/dpccs/venv/bin/...``, which does not exist on a
development machine or in CI, and verify refuses a unit whose program is
missing. So each unit is verified as a copy, byte-identical but for the
program path of ``ExecStart=``, which points at this checkout's installed
entry point (next to ``sys.executable``). Without ``systemd-analyze`` the test
is skipped, except in CI (``CI`` set), which installs systemd and must not skip.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
from systemd_box import unit_copy

REPO = Path(__file__).resolve().parents[1]
UNITS = {"dpccs-edge.service": "dpccs-edge", "dpccs-cloud.service": "dpccs-cloud"}
INSTALLED = "/opt/dpccs/venv/bin/"


def _need(what: str, reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{what} is required in CI: {reason}")
    pytest.skip(reason)


def _analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        _need("systemd-analyze", "systemd-analyze not installed (apt-get install systemd)")
    assert tool is not None
    return tool


def _verify(tool: str, unit: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [tool, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )


def _local_copy(name: str, program: str, into: Path) -> Path:
    try:
        return unit_copy(name, program, into)
    except FileNotFoundError as err:
        _need(program, str(err))
        raise


@pytest.mark.parametrize("name", sorted(UNITS))
def test_unit_verifies_with_empty_stderr(name: str, tmp_path: Path) -> None:
    tool = _analyze()
    copy = _local_copy(name, UNITS[name], tmp_path)
    done = _verify(tool, copy)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""


def test_verify_does_complain_about_a_broken_unit(tmp_path: Path) -> None:
    # The check above means something only if verify speaks up on a bad unit.
    tool = _analyze()
    copy = _local_copy("dpccs-edge.service", "dpccs-edge", tmp_path)
    copy.write_text(copy.read_text().replace("[Service]\n", "[Service]\nWatchdogSecs=2s\n"))
    assert "WatchdogSecs" in _verify(tool, copy).stderr


@pytest.mark.parametrize("name", sorted(UNITS))
def test_reload_sends_sighup_to_the_main_process(name: str) -> None:
    # Both daemons take SIGHUP as reload (tests/test_cloud_reload.py, test_edge_daemon.py).
    text = (REPO / "systemd" / name).read_text()
    assert "\nExecReload=/bin/kill -HUP $MAINPID\n" in text
