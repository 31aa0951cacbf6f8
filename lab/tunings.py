"""Named controller tunings the experiments compare, as cloud.toml ``[[nodes]]`` keys.

A tuning names only what it changes from the product's defaults (``common.defaults``
through :class:`common.config.NodeConfig`): ``shipped`` changes nothing, so the
experiments always measure whatever the product ships. :func:`resolve` reads a
tuning back through the real configuration loader, so the horizon, window and
everything else an experiment derives (the time the window is full, the step
time) come from the same place the pool takes them from.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from common.compensator import CompensatorPolicy
from common.config import CompensatorConfig, NodeConfig, load_cloud_config
from lab.harness import TomlTable, TomlValue, write_cloud_toml, write_key

#: Inputs of the node the experiments run (within the fake drive's 45-degree stop).
U_LIMIT_RAD = 0.7


@dataclass(frozen=True, slots=True)
class Tuning:
    """A controller setting of one experiment's node.

    Attributes
    ----------
    name
        Its name on command lines and in tables.
    description
        One line for results.md.
    node
        cloud.toml ``[[nodes]]`` keys it sets; every other key keeps the product's default.
    pid_only
        The operator holds the node on its bootstrap PID (no DDPC at all).
    """

    name: str
    description: str
    node: TomlTable
    pid_only: bool = False


SHIPPED = Tuning("shipped", "the product's defaults (cloud.toml without DDPC keys)", {})
#: The paper's method as it stands there: the plain least-squares predictor of a
#: j = 100 sliding window, updated every sample, without prefilter, gating or the
#: dither the pool adds during DDPC.
PAPER_PLAIN = Tuning(
    "paper",
    "the paper's plain DDPC: j = 100 sliding window, no prefilter, no gating, no DDPC dither, "
    "no delay-aware law",
    {
        "columns": 100,
        "ddpc_dither_rad": 0.0,
        "column_gate": False,
        "prefilter_hz": 0.0,
        "delay_aware": False,
    },
)
PID_ONLY = Tuning(
    "pid",
    "the bootstrap PID (9.0, 3.0, 7.5) only, held by 'dpccs-ctl set-mode pid'",
    {"dither_rad": 0.0, "ddpc_dither_rad": 0.0},
    pid_only=True,
)
#: The settings ``dpccs demo`` and ``dpccs experiment paper`` run (lab.scenario).
DEMO = Tuning(
    "demo",
    "dpccs demo's settings: lambda 1e-3, 0.01 / 0.005 rad bootstrap / DDPC dither",
    {"lambda": 1e-3, "dither_rad": 0.01, "ddpc_dither_rad": 0.005},
)

#: Every fixed tuning by name; :func:`conservative` derives one more from ``shipped``.
TUNINGS: Mapping[str, Tuning] = {t.name: t for t in (SHIPPED, PAPER_PLAIN, PID_ONLY, DEMO)}

#: How much heavier the conservative tuning weighs the input.
CONSERVATIVE_LAMBDA_FACTOR = 10.0


def shipped_policy() -> CompensatorPolicy:
    """The edge's compensator policy when edge.toml names none."""
    return CompensatorConfig().policy


def resolve(tuning: Tuning, sample_period_s: float | None = None) -> NodeConfig:
    """The node's full configuration under ``tuning``, as the pool would load it.

    Raises
    ------
    common.config.ConfigError
        If the tuning's keys are not valid cloud.toml ``[[nodes]]`` keys.
    """
    with tempfile.TemporaryDirectory(prefix="dpccs-tuning-") as tmp:
        work = Path(tmp)
        key = work / "node.key"
        write_key(key)
        node: dict[str, TomlValue] = {
            "id": 1,
            "key_id": 1,
            "key_file": key,
            "u_min_rad": -U_LIMIT_RAD,
            "u_max_rad": U_LIMIT_RAD,
            **tuning.node,
        }
        if sample_period_s is not None:
            node["sample_period_s"] = sample_period_s
        path = write_cloud_toml(
            work / "cloud.toml", port=1, control_socket=work / "cloud.sock", nodes=[node]
        )
        (config,) = load_cloud_config(path).nodes
    return config


def conservative(base: Tuning = SHIPPED) -> Tuning:
    """``base`` with lambda :data:`CONSERVATIVE_LAMBDA_FACTOR` times larger."""
    lam = resolve(base).lam * CONSERVATIVE_LAMBDA_FACTOR
    return Tuning(
        f"{base.name}-conservative",
        f"{base.name} with lambda x{CONSERVATIVE_LAMBDA_FACTOR:g} ({lam:g})",
        {**base.node, "lambda": lam},
        base.pid_only,
    )


def window_full_s(config: NodeConfig) -> float:
    """When the pool has its first full window: 2N + j - 1 samples after the first."""
    return (2 * config.horizon + config.columns - 1) * config.sample_period_s


def named(name: str) -> Tuning:
    """The tuning called ``name`` (``shipped-conservative`` and the like included).

    Raises
    ------
    ValueError
        No tuning has that name (the message lists them).
    """
    if name in TUNINGS:
        return TUNINGS[name]
    base = name.removesuffix("-conservative")
    if name != base and base in TUNINGS:
        return conservative(TUNINGS[base])
    known = [*TUNINGS, *(f"{t}-conservative" for t in TUNINGS)]
    raise ValueError(f"unknown tuning {name!r}; known: {', '.join(known)}")
