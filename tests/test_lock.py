"""The lock files pin everything pyproject.toml asks for, so no install step resolves.

``make install`` installs ``requirements.lock`` with ``--require-hashes``; a
dependency added to pyproject.toml without ``make lock`` would be missing from it
and pip would refuse the install only on a fresh machine. These tests catch that
in the checkout where the dependency was added.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
# Tools the venv needs that pyproject.toml does not name as a dependency.
BUILD_TOOLS = [*PYPROJECT["build-system"]["requires"], "pip"]
# Packages that never belong on the edge board (DESIGN.md: the edge imports nothing heavy).
HEAVY = {"numpy", "scipy", "rerun-sdk", "pyarrow"}


@dataclass(frozen=True)
class Pin:
    """One ``name==version`` entry of a lock with its hashes."""

    version: str
    hashes: frozenset[str]


_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
_HASH = re.compile(r"--hash=(sha256:[0-9a-f]{64})")


def parse_lock(text: str) -> dict[str, Pin]:
    """Pins of a ``uv pip compile --generate-hashes`` file, by canonical name."""
    pins: dict[str, Pin] = {}
    name, version, hashes = "", "", set[str]()
    for line in text.splitlines():
        if (m := _PIN.match(line)) is not None:
            if name:
                pins[name] = Pin(version, frozenset(hashes))
            name, version, hashes = canonicalize_name(m[1]), m[2], set()
        hashes.update(_HASH.findall(line))
    if name:
        pins[name] = Pin(version, frozenset(hashes))
    return pins


def unpinned(requirements: list[str], pins: dict[str, Pin]) -> list[str]:
    """The requirements that ``pins`` lacks, or pins at a version outside their range."""
    missing = []
    for text in requirements:
        req = Requirement(text)
        pin = pins.get(canonicalize_name(req.name))
        if pin is None or not req.specifier.contains(pin.version, prereleases=True):
            missing.append(text)
    return missing


def extra(name: str) -> list[str]:
    extras: dict[str, list[str]] = PYPROJECT["project"]["optional-dependencies"]
    return extras[name]


def lock(name: str) -> dict[str, Pin]:
    return parse_lock((REPO / name).read_text())


def everything() -> list[str]:
    extras: dict[str, list[str]] = PYPROJECT["project"]["optional-dependencies"]
    named = list(PYPROJECT["project"]["dependencies"])
    for requirements in extras.values():
        named += requirements
    # An extra made of other extras (lab = dpccs[edge,cloud]) names the project
    # itself, which no lock pins: those extras' own requirements are checked.
    own = canonicalize_name(PYPROJECT["project"]["name"])
    named = [r for r in named if canonicalize_name(Requirement(r).name) != own]
    return named + BUILD_TOOLS


def test_the_main_lock_pins_every_dependency_of_every_extra_and_the_build_tools() -> None:
    pins = lock("requirements.lock")
    assert len(pins) > len(everything()) // 2  # parsed for real, not an empty dict
    assert unpinned(everything(), pins) == []


def test_every_pin_carries_hashes() -> None:
    for name in ("requirements.lock", "requirements-edge.lock", "requirements-cloud.lock"):
        bare = [pkg for pkg, pin in lock(name).items() if not pin.hashes]
        assert bare == [], f"{name}: pins without a hash: {bare}"


@pytest.mark.parametrize(
    ("name", "extra_name"),
    [("requirements-edge.lock", "edge"), ("requirements-cloud.lock", "cloud")],
)
def test_a_deployment_lock_is_its_extra_at_the_versions_the_tests_ran_with(
    name: str, extra_name: str
) -> None:
    main, subset = lock("requirements.lock"), lock(name)
    assert unpinned(extra(extra_name) + BUILD_TOOLS, subset) == []
    differ = {pkg for pkg, pin in subset.items() if main.get(pkg) != pin}
    assert differ == set(), f"{name} disagrees with requirements.lock on {sorted(differ)}"


def test_the_edge_lock_holds_nothing_heavy() -> None:
    assert HEAVY & set(lock("requirements-edge.lock")) == set()


def test_the_check_notices_a_dependency_added_without_relocking() -> None:
    pins = parse_lock(
        "pyserial==3.5 \\\n    --hash=sha256:" + "0" * 64 + "\n    # via dpccs\n"
        "numpy==1.20.0 ; python_full_version < '3.12' \\\n    --hash=sha256:" + "1" * 64 + "\n"
    )
    assert pins["pyserial"] == Pin("3.5", frozenset({"sha256:" + "0" * 64}))
    assert pins["numpy"].version == "1.20.0"
    assert unpinned(["pyserial>=3.5,<4"], pins) == []
    assert unpinned(["pyserial>=4"], pins) == ["pyserial>=4"]  # pinned outside its range
    assert unpinned(["numpy>=1.26"], pins) == ["numpy>=1.26"]
    assert unpinned(["rerun-sdk>=0.41,<0.42"], pins) == ["rerun-sdk>=0.41,<0.42"]


def test_make_installs_only_from_the_lock() -> None:
    """Every pip install in the Makefile is hash-checked or installs no dependencies."""
    makefile = (REPO / "Makefile").read_text()
    installs = [line for line in makefile.splitlines() if "pip install" in line]
    assert len(installs) >= 2
    for line in installs:
        assert "--require-hashes" in line or "--no-deps" in line, line
    assert "-r $(LOCK)" in makefile
