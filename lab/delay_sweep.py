"""``dpccs experiment delay``: step IAE, ISE and overshoot against the round trip.

The paper's central claim (issue 15): the compensator keeps DDPC working under a
delay that breaks it without one. Every loop is the product's own edge and pool
cores on a simulated clock (:mod:`lab.closed_loop`) with the ideal-sensor
ball-beam. The link gives every packet the same delay, a round trip of
``(d + 0.3) Ts`` (half each way, the pool's cycle included) for ``d`` = 0 ... 12,
so an answer lands ``d`` ticks late with 0.3 Ts to spare; jittered profiles
(:data:`JITTER_PROFILES`, and those of ``--profile-file``) add points at their
measured mean round trip. Curves, per tuning:

==============  ===================================================================
``off``         the edge applies element 0 of the newest sequence (no compensator)
``paper``       the paper's compensator, tau = [delay / Ts]
``aligned``     the element computed for the current tick
``aligned-da``  aligned, and the pool's delay-aware DDPC (``delay_aware = true``)
``aligned-da-N+d``  the same with the horizon sized by hand: ``horizon = N + d``,
                ``columns = j - 2d`` (at least ``3 (N + d)``): a labelled extra
==============  ===================================================================

Every other setting is the tuning's (:mod:`lab.tunings`): ``shipped`` is the
product's defaults, ``shipped-conservative`` the same with lambda ten times larger.
The ceiling of a tuning is its ``d = 0`` IAE (mean over the policies' runs: at
``d = 0`` they apply the same element). A few points run again as real processes
through ``dpccs-wan`` (:mod:`lab.real_runs`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.compensator import CompensatorPolicy
from lab.closed_loop import (
    CLOUD_COMPUTE_S,
    LoopCase,
    ddpc_at,
    quiet_pool_log,
    run_loops,
    step_figures,
)
from lab.experiment import Provenance, cell, spread
from lab.harness import Interrupted, TomlValue
from lab.plant import BallBeamParams
from lab.real_runs import RealOutcome, comma_names, run_real_batches, say, write_plant_file
from lab.robustness import AFTER_STEP_S, R0_M, STEP_M, SUBSTEP_S, step_time_s
from lab.scenario import (
    END_MARGIN_M,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_USAGE,
    NodePlan,
    RunPlan,
    jsonable,
)
from lab.tunings import U_LIMIT_RAD, Tuning, named, resolve, shipped_policy
from lab.wan.impairments import FixedDelay, Link
from lab.wan.profiles import Profile, select_profiles

#: Round trips of the sweep: (d + SPARE) Ts for d in DELAY_TICKS.
DELAY_TICKS = tuple(range(13))
QUICK_DELAY_TICKS = (0, 4, 8, 12)
SPARE_TICKS = 0.3
#: The jittered profiles of the sweep (points at their measured mean round trip).
JITTER_PROFILES = ("paper-beijing-17h", "paper-guangzhou-17h", "slow")
QUICK_JITTER_PROFILES = ("slow",)
DEFAULT_TUNINGS = ("shipped", "shipped-conservative")
DEFAULT_SEEDS = 5
QUICK_SEEDS = 2
#: The ranges results.md states: up to which round trip a policy stays within these
#: multiples of its tuning's zero-delay IAE.
RATIOS = (1.2, 1.5)
#: Points run again as real processes: (d, policy), shipped tuning, seed 1 .. --real-seeds.
REAL_POINTS = ((0, "aligned"), (4, "off"), (4, "aligned-da"), (8, "off"), (8, "aligned-da"))
DEFAULT_REAL_SEEDS = 1
HAND_SIZED = "aligned-da-N+d"


@dataclass(frozen=True, slots=True)
class Policy:
    """A curve: the edge's compensator policy and the pool's delay-aware switch."""

    name: str
    description: str
    edge: CompensatorPolicy
    delay_aware: bool = False
    hand_sized: bool = False


POLICIES = (
    Policy("off", "no compensator: element 0 of the newest sequence", CompensatorPolicy.OFF),
    Policy("paper", "the paper's compensator, tau = [delay / Ts]", CompensatorPolicy.PAPER),
    Policy("aligned", "the element computed for the current tick", CompensatorPolicy.ALIGNED),
    Policy(
        "aligned-da",
        "aligned, and delay-aware DDPC (delay_aware = true), horizon as the tuning has it",
        CompensatorPolicy.ALIGNED,
        delay_aware=True,
    ),
    Policy(
        HAND_SIZED,
        "aligned + delay-aware with the horizon sized by hand: N + d, j - 2d columns "
        "(at least 3 (N + d))",
        CompensatorPolicy.ALIGNED,
        delay_aware=True,
        hand_sized=True,
    ),
)
POLICIES_BY_NAME = {p.name: p for p in POLICIES}


def round_trip_s(d: int, ts: float) -> float:
    """The sweep's round trip at ``d``: ``(d + 0.3) Ts``."""
    return (d + SPARE_TICKS) * ts


def one_way_s(d: int, ts: float) -> float:
    """Each direction's delay at ``d``: half the round trip, less half the pool's cycle."""
    return max(0.0, (round_trip_s(d, ts) - CLOUD_COMPUTE_S) / 2)


def constant_link(d: int, ts: float) -> Link:
    """One direction of the round trip at ``d`` (:func:`one_way_s`)."""
    return Link(delay=FixedDelay(one_way_s(d, ts)))


def profile_file_text(delays: Sequence[int], ts: float) -> str:
    """A ``dpccs-wan --profile-file`` defining ``rt-<d>``, the sweep's round trip at each ``d``."""
    lines = []
    for d in delays:
        lines += [
            f"[profile.rt-{d}]",
            f'description = "constant round trip {round_trip_s(d, ts) * 1e3:g} ms"',
            f"delay = {{ fixed_ms = {one_way_s(d, ts) * 1e3!r} }}",
            "",
        ]
    return "\n".join(lines)


def node_keys(tuning: Tuning, policy: Policy, d: int) -> dict[str, TomlValue]:
    """cloud.toml keys of a loop: the tuning's, the policy's, the hand-sized horizon."""
    keys: dict[str, TomlValue] = dict(tuning.node)
    # Explicit either way: the product's default may be on, and a delay-aware node is
    # refused unless its edge runs the aligned compensator.
    keys["delay_aware"] = policy.delay_aware
    if policy.hand_sized:
        keys["delay_horizon"] = False
        cfg = resolve(tuning)
        horizon = cfg.horizon + d
        keys["horizon"] = horizon
        keys["columns"] = max(cfg.columns - 2 * d, 3 * horizon)
    return keys


@dataclass(frozen=True, slots=True)
class Point:
    """One loop of the sweep and its step figures (true position)."""

    tuning: str
    policy: str
    network: str  # "rt-<d>" for the constant round trips, else the profile's name
    d: int | None
    seed: int
    round_trip_ms: float  # nominal for rt-<d>, measured mean for a profile
    iae_mm_s: float
    ise_mm2_s: float
    overshoot_mm: float
    settle_s: float
    end_contacts: int
    closest_to_end_mm: float
    first_ddpc_s: float | None
    ddpc_at_step: bool

    @property
    def end_contact(self) -> bool:
        """The ball touched an end or came within :data:`END_MARGIN_M` of one."""
        return self.end_contacts > 0 or self.closest_to_end_mm < END_MARGIN_M * 1e3


@dataclass(frozen=True, slots=True)
class Sweep:
    """What one run of the experiment covers."""

    tunings: tuple[str, ...]
    policies: tuple[str, ...]
    delays: tuple[int, ...]
    profiles: Mapping[str, Profile]
    seeds: int


def _plant(seed: int) -> BallBeamParams:
    return BallBeamParams(substep=SUBSTEP_S, seed=seed)


def run_sweep(sweep: Sweep, say: Callable[[str], None]) -> list[Point]:
    """Every loop of ``sweep``, one pool per tuning; progress through ``say``."""
    points: list[Point] = []
    for t, name in enumerate(sweep.tunings, start=1):
        tuning = named(name)
        ts = resolve(tuning).sample_period_s
        at_s = step_time_s(tuning)
        cases: list[LoopCase] = []
        meta: list[tuple[str, str, int | None, float | None]] = []
        links: list[tuple[str, int | None, Link, Link, float | None]] = [
            (f"rt-{d}", d, constant_link(d, ts), constant_link(d, ts), round_trip_s(d, ts))
            for d in sweep.delays
        ]
        links += [(n, None, p.uplink, p.downlink, None) for n, p in sweep.profiles.items()]
        for network, d, up, down, nominal in links:
            for pname in sweep.policies:
                policy = POLICIES_BY_NAME[pname]
                if policy.hand_sized and d is None:
                    continue  # no d to size it by
                for seed in range(1, sweep.seeds + 1):
                    cases.append(
                        LoopCase(
                            label=f"{name}|{pname}|{network}",
                            plant=_plant(seed),
                            uplink=up,
                            downlink=down,
                            node=node_keys(tuning, policy, d or 0),
                            policy=policy.edge,
                            reference_m=R0_M,
                            steps=((at_s, R0_M + STEP_M),),
                            seed=seed,
                            u_limit_rad=U_LIMIT_RAD,
                        )
                    )
                    meta.append((pname, network, d, nominal))
        duration = at_s + AFTER_STEP_S
        head = f"delay: {name} ({t}/{len(sweep.tunings)}): {len(cases)} loops"

        def progress(t_s: float, head: str = head, duration: float = duration) -> None:
            if round(t_s) % 5 == 0:
                say(f"{head}, {t_s:4.0f} / {duration:g} s simulated")

        traces = run_loops(cases, duration, sample_period_s=ts, progress=progress)
        for trace, (pname, network, d, nominal) in zip(traces, meta, strict=True):
            fig = step_figures(trace, at_s)
            after = trace.t >= (trace.first_ddpc_s or 0.0)
            measured = trace.delay_ms[after]
            measured = measured[np.isfinite(measured)]
            rt_ms = nominal * 1e3 if nominal is not None else float(np.mean(measured))
            points.append(
                Point(
                    tuning=name,
                    policy=pname,
                    network=network,
                    d=d,
                    seed=trace.case.seed,
                    round_trip_ms=rt_ms,
                    iae_mm_s=fig.iae_mm_s,
                    ise_mm2_s=fig.ise_mm2_s,
                    overshoot_mm=fig.overshoot_mm,
                    settle_s=fig.settle_s,
                    end_contacts=trace.end_contacts,
                    closest_to_end_mm=trace.closest_to_end_m * 1e3,
                    first_ddpc_s=trace.first_ddpc_s,
                    ddpc_at_step=ddpc_at(trace, at_s),
                )
            )
        say(f"{head}: done")
    return points


# --- reading the sweep ------------------------------------------------------------------


def ceiling_iae(points: Sequence[Point], tuning: str) -> float:
    """The tuning's zero-delay IAE: the mean over every policy's runs at ``d = 0``."""
    at_zero = [p.iae_mm_s for p in points if p.tuning == tuning and p.d == 0]
    return float(np.mean(at_zero)) if at_zero else math.nan


@dataclass(frozen=True, slots=True)
class CurvePoint:
    """A policy at one round trip, over its seeds."""

    d: int
    round_trip_ms: float
    iae: list[float]
    ise: list[float]
    overshoot_max_mm: float
    end_contacts: int
    ddpc_at_step: int

    @property
    def iae_mean(self) -> float:
        """Mean step IAE over the seeds (mm·s)."""
        return float(np.mean(self.iae))


def curve(points: Sequence[Point], tuning: str, policy: str) -> list[CurvePoint]:
    """A policy's constant-round-trip points, by ``d``."""
    by_d: dict[int, list[Point]] = {}
    for p in points:
        if p.tuning == tuning and p.policy == policy and p.d is not None:
            by_d.setdefault(p.d, []).append(p)
    return [
        CurvePoint(
            d,
            g[0].round_trip_ms,
            [p.iae_mm_s for p in g],
            [p.ise_mm2_s for p in g],
            max(p.overshoot_mm for p in g),
            sum(p.end_contact for p in g),
            sum(p.ddpc_at_step for p in g),
        )
        for d, g in sorted(by_d.items())
    ]


@dataclass(frozen=True, slots=True)
class Range:
    """Up to where a policy stays within ``ratio`` of its tuning's zero-delay IAE.

    ``up_to`` is the last point of the unbroken run from the smallest ``d`` that
    stays within (no end contact either), ``None`` if even the first does not;
    ``broken_at`` the first point that does not (``None``: none in the sweep).
    """

    ratio: float
    up_to: CurvePoint | None
    broken_at: CurvePoint | None


def within(points: Sequence[Point], tuning: str, policy: str, ratio: float) -> Range:
    """The :class:`Range` of ``policy`` under ``tuning`` for ``ratio``."""
    ceiling = ceiling_iae(points, tuning)
    last = None
    for c in curve(points, tuning, policy):
        if not (c.iae_mean <= ratio * ceiling and c.end_contacts == 0):
            return Range(ratio, last, c)
        last = c
    return Range(ratio, last, None)


def _range_text(r: Range) -> str:
    def at(c: CurvePoint) -> str:
        return f"d = {c.d} ({c.round_trip_ms:.0f} ms)"

    held = "nowhere" if r.up_to is None else f"up to {at(r.up_to)}"
    if r.broken_at is None:
        return f"{held}, the whole sweep"
    why = "an end contact" if r.broken_at.end_contacts else f"{r.broken_at.iae_mean:.1f} mm·s"
    return f"{held}; first out at {at(r.broken_at)}: {why}"


def shipped_curve(tuning: Tuning) -> str:
    """The policy curve that is the product's own configuration under ``tuning``."""
    edge = shipped_policy()
    aware = resolve(tuning).delay_aware
    for p in POLICIES:
        if p.edge is edge and p.delay_aware == aware and not p.hand_sized:
            return p.name
    return "none"


# --- real processes ---------------------------------------------------------------------


def real_plans(
    points: Sequence[tuple[int, str]], seeds: int, out: Path, tuning: Tuning
) -> tuple[list[RunPlan], dict[int, tuple[int, str]]]:
    """One batch per seed, a node per point, the round trips as a profile file for dpccs-wan."""
    ts = resolve(tuning).sample_period_s
    at_s = step_time_s(tuning)
    plans = []
    of_node: dict[int, tuple[int, str]] = {}
    for seed in range(1, seeds + 1):
        batch = out / "real" / f"s{seed}"
        batch.mkdir(parents=True, exist_ok=True)
        profile_file = batch / "profiles.toml"
        profile_file.write_text(profile_file_text(sorted({d for d, _ in points}), ts))
        nodes = []
        for i, (d, pname) in enumerate(points, start=1):
            policy = POLICIES_BY_NAME[pname]
            node_id = 100 * seed + i
            of_node[node_id] = (d, pname)
            nodes.append(
                NodePlan(
                    node_id=node_id,
                    label=f"{pname}|rt-{d}",
                    profile=f"rt-{d}",
                    policy=policy.edge,
                    reference_m=R0_M,
                    reference_steps=((at_s, R0_M + STEP_M),),
                    delay_aware=policy.delay_aware,
                    tuning=node_keys(tuning, policy, d),
                )
            )
        plant = write_plant_file(batch / "plant.toml", _plant(seed))
        plans.append(
            RunPlan(
                tuple(nodes), at_s + AFTER_STEP_S, seed, plant, batch, profile_file=profile_file
            )
        )
    return plans, of_node


def real_rows(
    outcomes: Sequence[RealOutcome],
    of_node: Mapping[int, tuple[int, str]],
    points: Sequence[Point],
    tuning: str,
) -> list[str]:
    """results.md rows: each real-process point next to the in-process one of ``tuning``."""
    lines = [
        "| d | round trip ms in-process | round trip ms real (measured mean) | policy "
        "| IAE mm·s in-process | IAE mm·s real | overshoot mm in-process | overshoot mm real "
        "| end contacts in-process | end contacts real |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[int, str], list[RealOutcome]] = {}
    for o in outcomes:
        groups.setdefault(of_node[o.node_id], []).append(o)
    for (d, pname), real in sorted(groups.items()):
        sim = [p for p in points if (p.tuning, p.d, p.policy) == (tuning, d, pname)]
        figs = [o.figures for o in real if o.figures is not None]
        measured = [o.round_trip_ms for o in real if o.round_trip_ms is not None]
        lines.append(
            f"| {d} | {sim[0].round_trip_ms if sim else math.nan:.0f} "
            f"| {cell(spread(measured), 1.0, 1)} | `{pname}` "
            f"| {cell(spread([p.iae_mm_s for p in sim]), 1.0, 1)} "
            f"| {cell(spread([f.iae_mm_s for f in figs]), 1.0, 1)} "
            f"| {cell(spread([p.overshoot_mm for p in sim]), 1.0, 1)} "
            f"| {cell(spread([f.overshoot_mm for f in figs]), 1.0, 1)} "
            f"| {sum(p.end_contact for p in sim)}/{len(sim)} "
            f"| {sum(o.end_contact for o in real)}/{len(real)} |"
        )
        lines += [f"  - node {o.node_id}: {o.problem}" for o in real if o.problem is not None]
    return lines


def _table(points: Sequence[Point], tuning: str, policies: Sequence[str]) -> list[str]:
    ceiling = ceiling_iae(points, tuning)
    head = "| d | round trip ms | " + " | ".join(f"`{p}`" for p in policies) + " |"
    lines = [
        "Cells: step IAE mm·s mean ± sd (× the zero-delay IAE) / ISE mm²·s mean / largest "
        "overshoot mm / runs with an end contact; *in DDPC n* when only n of the runs were "
        "in DDPC at the step (the others stepped under PID).",
        "",
        head,
        "|---|---|" + "---|" * len(policies),
    ]
    curves = {p: {c.d: c for c in curve(points, tuning, p)} for p in policies}
    for d in sorted({d for c in curves.values() for d in c}):
        cells = []
        rt = math.nan
        for p in policies:
            c = curves[p].get(d)
            if c is None:
                cells.append("—")
                continue
            rt = c.round_trip_ms
            sp = spread(c.iae)
            pid = "" if c.ddpc_at_step == len(c.iae) else f" / in DDPC {c.ddpc_at_step}"
            cells.append(
                f"{cell(sp, 1.0, 1)} (×{c.iae_mean / ceiling:.2f}) / {np.mean(c.ise):.0f} / "
                f"{c.overshoot_max_mm:.1f} / {c.end_contacts}{pid}"
            )
        lines.append(f"| {d} | {rt:.0f} | " + " | ".join(cells) + " |")
    return lines


def _jitter_table(points: Sequence[Point], tuning: str, policies: Sequence[str]) -> list[str]:
    ceiling = ceiling_iae(points, tuning)
    profiles = list(dict.fromkeys(p.network for p in points if p.d is None))
    if not profiles:
        return []
    lines = [
        "| profile | measured mean round trip ms | "
        + " | ".join(f"`{p}`" for p in policies if not POLICIES_BY_NAME[p].hand_sized)
        + " |",
        "|---|---|" + "---|" * sum(not POLICIES_BY_NAME[p].hand_sized for p in policies),
    ]
    for network in profiles:
        cells = []
        rts = []
        for pname in policies:
            if POLICIES_BY_NAME[pname].hand_sized:
                continue
            g = [p for p in points if (p.tuning, p.network, p.policy) == (tuning, network, pname)]
            rts += [p.round_trip_ms for p in g]
            sp = spread([p.iae_mm_s for p in g])
            ratio = (sp.mean or math.nan) / ceiling
            contacts = sum(p.end_contact for p in g)
            cells.append(f"{cell(sp, 1.0, 1)} (×{ratio:.2f}), {contacts} contacts")
        lines.append(f"| `{network}` | {np.mean(rts):.0f} | " + " | ".join(cells) + " |")
    return lines


def results_markdown(
    provenance: Provenance,
    sweep: Sweep,
    points: Sequence[Point],
    real: Sequence[str],
    figures: Sequence[Path],
    failures: Sequence[str],
) -> str:
    """results.md of the sweep: set-up, ranges computed from the run, tables, figures."""
    lines = [
        "# Step IAE against the round trip, per compensator policy",
        "",
        provenance.markdown() + " Every number below is computed from this run; every "
        "loop's figures are in `results.json`.",
        "",
        "## Set-up",
        "",
        "- **Loops**: in-process (`lab.closed_loop`): the product's edge core (compensator, "
        "guard, fallback PID) and pool cores from real edge.toml / cloud.toml, the "
        f"ideal-sensor ball-beam (RK4, {SUBSTEP_S * 1e3:g} ms substeps), tick by tick on a "
        "simulated clock.",
        f"- **Round trips**: constant, (d + {SPARE_TICKS:g}) Ts for d in "
        f"{', '.join(map(str, sweep.delays))}, half each way (the pool's "
        f"{CLOUD_COMPUTE_S * 1e3:g} ms cycle included); jittered profiles: "
        + (", ".join(f"`{n}` ({p.description})" for n, p in sweep.profiles.items()) or "none")
        + ".",
        f"- **Schedule**: r = {R0_M:g} m, a {STEP_M * 1e3:g} mm step 20 s after the window is "
        f"first full, {AFTER_STEP_S:g} s after it; seeds per point: {sweep.seeds}. Figures "
        "from the ball's true position.",
        "- **Policies**: "
        + "; ".join(f"`{p}` {POLICIES_BY_NAME[p].description}" for p in sweep.policies)
        + ".",
        "- **Tunings**:",
    ]
    for name in sweep.tunings:
        tuning = named(name)
        cfg = resolve(tuning)
        keys = ", ".join(f"{k} = {v}" for k, v in tuning.node.items()) or "none"
        lines.append(
            f"  - `{name}`: {tuning.description}. Keys set: {keys}; resolved N = "
            f"{cfg.horizon}, j = {cfg.columns}, λ = {cfg.lam:g}, delay_aware = "
            f"{str(cfg.delay_aware).lower()}; step at {step_time_s(tuning):g} s. The "
            f"product's own configuration is the `{shipped_curve(tuning)}` curve (edge "
            f"policy `{shipped_policy().value}`)."
        )
    lines += [
        "- The **zero-delay IAE** of a tuning is the mean over every policy's runs at d = 0; "
        "a policy *stays within* a ratio up to the last d of the unbroken run from d = 0 "
        "whose mean IAE is within that ratio of it, with no end contact.",
        "",
        "## Where each policy holds",
        "",
    ]
    for name in sweep.tunings:
        ceiling = ceiling_iae(points, name)
        lines += [f"### `{name}` (zero-delay IAE {ceiling:.1f} mm·s)", ""]
        for pname in sweep.policies:
            parts = [f"{r:g}x: {_range_text(within(points, name, pname, r))}" for r in RATIOS]
            lines.append(f"- `{pname}`: " + "; ".join(parts) + ".")
        lines += ["", *_table(points, name, sweep.policies), ""]
        jitter = _jitter_table(points, name, sweep.policies)
        if jitter:
            lines += ["Jittered profiles:", "", *jitter, ""]
    if real:
        lines += [
            "## In-process against real processes",
            "",
            f"Tuning `{sweep.tunings[0]}`; the real round trip adds the kernel, the "
            "processes' scheduling and the pool's real compute to the emulated delay, so a "
            "real point can sit a tick further than its d (compare the two round-trip "
            "columns), which matters most where a curve is steep.",
            "",
            *real,
            "",
        ]
    lines += ["## Figures", "", *[f"![{f.stem}]({f.name})" for f in figures]]
    if failures:
        lines += ["", "## Failures", "", *[f"- {f}" for f in failures]]
    return "\n".join(lines) + "\n"


def write_figure(points: Sequence[Point], sweep: Sweep, out: Path) -> Path:
    """IAE against the round trip, one curve per policy, a panel per tuning."""
    # Imported here: matplotlib is slow to load and only the figure needs it.
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, len(sweep.tunings), figsize=(6.5 * len(sweep.tunings), 4.8), squeeze=False
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, name in zip(axes[0], sweep.tunings, strict=True):
        ceiling = ceiling_iae(points, name)
        for i, pname in enumerate(sweep.policies):
            c = curve(points, name, pname)
            if not c:
                continue
            colour = colours[i % len(colours)]
            x = [p.round_trip_ms for p in c]
            ax.errorbar(
                x,
                [p.iae_mean for p in c],
                yerr=[float(np.std(p.iae)) for p in c],
                color=colour,
                marker="o",
                markersize=3,
                capsize=2,
                linestyle="--" if POLICIES_BY_NAME[pname].hand_sized else "-",
                label=pname,
            )
            jit = [p for p in points if (p.tuning, p.policy) == (name, pname) and p.d is None]
            if jit:
                ax.plot(
                    [p.round_trip_ms for p in jit],
                    [p.iae_mm_s for p in jit],
                    linestyle="none",
                    marker="x",
                    color=colour,
                    alpha=0.6,
                )
        for ratio in RATIOS:
            ax.axhline(ratio * ceiling, color="grey", linewidth=0.7, linestyle=":")
            ax.annotate(f"{ratio:g}x", (0, ratio * ceiling), fontsize=7, color="grey")
        ax.set_yscale("log")
        ax.set_xlabel("round trip, ms (o: constant, x: jittered profiles, one per run)")
        ax.set_ylabel("step IAE, mm·s (mean ± sd over seeds)")
        ax.set_title(name)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig-iae-vs-round-trip.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- the command ------------------------------------------------------------------------


def run_delay(args: argparse.Namespace) -> int:
    """``dpccs experiment delay``; the exit status (docs/experiments.md)."""
    try:
        profiles = select_profiles(
            comma_names(args.profiles),
            args.profile_file,
            QUICK_JITTER_PROFILES if args.quick else JITTER_PROFILES,
        )
        tunings = tuple(comma_names(args.tunings) or DEFAULT_TUNINGS)
        for name in tunings:
            named(name)
        delays = (
            tuple(int(d) for d in comma_names(args.delays) or ())
            if args.delays
            else (QUICK_DELAY_TICKS if args.quick else DELAY_TICKS)
        )
        if not delays or min(delays) < 0 or 0 not in delays:
            raise ValueError("--delays must be ticks >= 0 and include 0 (the ceiling)")
    except ValueError as err:
        print(f"dpccs experiment delay: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    seeds = args.seeds or (QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    real_seeds = args.real_seeds
    if real_seeds is None:
        real_seeds = 0 if args.quick else DEFAULT_REAL_SEEDS
    sweep = Sweep(tunings, tuple(p.name for p in POLICIES), delays, profiles, seeds)
    out: Path = args.out
    quiet_pool_log()
    command = " ".join(["dpccs experiment delay", *args.argv])
    provenance = Provenance.start(command)
    out.mkdir(parents=True, exist_ok=True)
    say(f"{command}: real processes for {real_seeds} seed(s)")
    failures: list[str] = []
    real: list[str] = []
    try:
        points = run_sweep(sweep, say)
        chosen = [(d, p) for d, p in REAL_POINTS if d in delays]
        if real_seeds and chosen:
            plans, of_node = real_plans(chosen, real_seeds, out, named(tunings[0]))
            outcomes, failures = run_real_batches(plans, {}, "delay")
            real = real_rows(outcomes, of_node, points, tunings[0])
    except Interrupted as err:
        print(f"dpccs experiment delay: {err}; no results written", file=sys.stderr)
        return EXIT_PROCESS
    figures = [write_figure(points, sweep, out)]
    text = results_markdown(provenance, sweep, points, real, figures, failures)
    (out / "results.md").write_text(text, encoding="utf-8")
    ranges = {
        f"{t}|{p}|{r:g}": dataclasses.asdict(within(points, t, p, r))
        for t in tunings
        for p in sweep.policies
        for r in RATIOS
    }
    payload = {
        **provenance.as_json(),
        "ceiling_iae_mm_s": {t: ceiling_iae(points, t) for t in tunings},
        "ranges": ranges,
        "points": [dataclasses.asdict(p) for p in points],
        "failures": failures,
    }
    (out / "results.json").write_text(json.dumps(jsonable(payload), indent=1) + "\n")
    say(f"wrote {out / 'results.md'}, {out / 'results.json'}, {figures[0]}")
    return EXIT_PROCESS if failures else EXIT_OK
