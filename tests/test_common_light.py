"""Importing every module of ``common`` loads nothing numeric: the edge has no numpy.

Each check runs in a fresh interpreter, because this test process has long since
imported numpy through other tests and plugins.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "rerun")

# Discovers modules with pkgutil so that new ones are covered without editing this test.
_PROBE = """
import importlib, json, pkgutil, sys
{prelude}
import common
names = ["common"] + [m.name for m in pkgutil.walk_packages(common.__path__, "common.")]
for name in names:
    importlib.import_module(name)
heavy = sorted(m for m in sys.modules if m.partition(".")[0].startswith({heavy!r}))
print(json.dumps({{"imported": names, "heavy": heavy}}))
"""


def probe(prelude: str = "") -> dict[str, list[str]]:
    """Import all of ``common`` in a new interpreter; report what it imported and what leaked."""
    done = subprocess.run(
        [sys.executable, "-c", _PROBE.format(prelude=prelude, heavy=HEAVY)],
        cwd=REPO,  # `common` from this checkout, also without an installed distribution
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, f"importing common failed:\n{done.stderr}"
    result: dict[str, list[str]] = json.loads(done.stdout.splitlines()[-1])
    return result


def test_importing_all_of_common_loads_no_numpy_scipy_or_rerun() -> None:
    result = probe()
    # Discovery really found the package's modules (so the check is not vacuous).
    assert {"common", "common.protocol", "common.defaults"} <= set(result["imported"])
    assert result["heavy"] == [], f"common pulled in {result['heavy']}"


def test_the_probe_notices_a_heavy_import() -> None:
    """The same probe, with numpy imported on purpose, must report it."""
    assert "numpy" in probe(prelude="import numpy")["heavy"]
