"""``dpccs experiment robustness``: plants x networks x seeds x controllers, pass or fail.

The acceptance of the real-sensor issue (14), measured. Every loop is the
product's own edge core (guard included) and pool cores on a simulated clock
(:mod:`lab.closed_loop`), a ball-beam from :data:`PLANTS` and a link from a
delay profile. A loop starts at its plant's start position with the reference
at :data:`R0_M`, steps by :data:`STEP_M` at :func:`step_time_s` (20 s after the
controller's window is first full, so the step falls well inside DDPC) and runs
:data:`AFTER_STEP_S` more. Each (plant, network, controller) cell gets a
verdict from :func:`verdicts`; a deliberately wrong pool (every answer rewritten,
:data:`lab.fake_cloud.WRONG_KINDS`) adds a row that only the edge's guard can
pass. A few cells run again as real processes (:mod:`lab.real_runs`).

Controllers are named tunings (:mod:`lab.tunings`): ``shipped`` is whatever the
product's defaults are, so the same command measures each new default.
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
from typing import Any

import numpy as np
import numpy.typing as npt

from lab.closed_loop import (
    LoopCase,
    LoopTrace,
    ddpc_at,
    quiet_pool_log,
    run_loops,
    step_figures,
    step_figures_of,
)
from lab.experiment import Provenance, cell, spread
from lab.fake_cloud import WRONG_KINDS
from lab.harness import Interrupted
from lab.plant import BallBeamParams
from lab.real_runs import RealOutcome, comma_names, run_real_batches, say, write_plant_file
from lab.scenario import (
    END_MARGIN_M,
    EXIT_CHECK,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_USAGE,
    NodePlan,
    RunPlan,
    jsonable,
)
from lab.tunings import U_LIMIT_RAD, Tuning, named, resolve, shipped_policy, window_full_s
from lab.wan.profiles import Profile, select_profiles

FloatArray = npt.NDArray[np.float64]

#: The reference from the start, the step and how long the run goes on after it.
R0_M = 0.2
STEP_M = 0.05
AFTER_STEP_S = 12.0
#: The step comes this long after the controller's first full window.
STEP_AFTER_WINDOW_S = 20.0
#: RK4 substep of the simulated plant (s): 4 per tick, as the lead's sweeps ran.
SUBSTEP_S = 0.005

#: The acceptance of issue 14, per run (noise up to JUDGED_NOISE_M) ...
OVERSHOOT_LIMIT_MM = 25.0
SETTLE_LIMIT_S = 6.0
FINAL_SLACK_MM = 1.0
#: ... above it only "no end contact" is judged ...
JUDGED_NOISE_M = 0.001
#: ... and per cell at IAE_NOISE_M: the step IAE against the noise-free cell's and PID's.
IAE_NOISE_M = 0.001
IAE_RATIO_LIMIT = 1.3

DEFAULT_SEEDS = 5
QUICK_SEEDS = 2
DEFAULT_CONTROLLERS = ("shipped", "paper", "pid")
#: Two of the paper's rows (its quietest and its busiest Beijing window), then the harsher links.
DEFAULT_NETWORKS = ("paper-beijing-8h", "paper-beijing-17h", "lossy", "slow")
QUICK_NETWORKS = ("paper-beijing-17h", "slow")
#: The controller the wrong-cloud row runs (its edge, guard included, is the product's).
WRONG_CLOUD_CONTROLLER = "shipped"
WRONG_CLOUD_PLANT = "noise-1mm"
#: Cells run again as real processes: (plant, network, controller).
REAL_CELLS = (
    ("noise-1mm", "paper-beijing-17h", "shipped"),
    ("noise-1mm", "paper-beijing-17h", "pid"),
    ("noise-0", "slow", "shipped"),
)
DEFAULT_REAL_SEEDS = 2


@dataclass(frozen=True, slots=True)
class PlantCase:
    """A row of the plant matrix: a name and what it changes from the paper's ball-beam."""

    name: str
    description: str
    overrides: Mapping[str, float]

    def params(self, seed: int) -> BallBeamParams:
        """The plant of one loop (``seed`` seeds its sensor noise)."""
        params: dict[str, Any] = {"substep": SUBSTEP_S, **self.overrides, "seed": seed}
        return BallBeamParams(**params)

    @property
    def noise_std_m(self) -> float:
        """The sensor's noise standard deviation (m)."""
        return float(self.overrides.get("noise_std", 0.0))


def _noisy(mm: float) -> PlantCase:
    return PlantCase(
        f"noise-{mm:g}mm",
        f"sensor noise {mm:g} mm (sd), 0.5 mm quantisation",
        {"noise_std": mm / 1e3, "quantisation": 0.0005},
    )


#: The paper's ball-beam with an ideal sensor, the ball at rest at the plant's default start
#: (0.1 m, 10 cm from the reference), then one change at a time.
#: The ball's inertia stays the paper's J_b, so its mass changes the plant's gain
#: m / (m + J_b / R^2) (0.714 for the paper's ball): x0.74 at 50 g, x1.22 at 300 g.
PLANTS: tuple[PlantCase, ...] = (
    PlantCase("noise-0", "ideal sensor (no noise, no quantisation)", {}),
    _noisy(0.5),
    _noisy(1.0),
    _noisy(2.0),
    PlantCase(
        "far-start", "ball at rest 15 cm from the reference (0.05 m)", {"initial_position": 0.05}
    ),
    PlantCase(
        "slow-servo",
        "servo natural frequency 20 rad/s, rate limit 3 rad/s (paper-like drive: 40, 10)",
        {"servo_natural_frequency": 20.0, "servo_rate_limit": 3.0},
    ),
    PlantCase("light-ball", "50 g ball, the paper's J_b (gain x0.74)", {"ball_mass": 0.05}),
    PlantCase("heavy-ball", "300 g ball, the paper's J_b (gain x1.22)", {"ball_mass": 0.3}),
)
PLANTS_BY_NAME = {p.name: p for p in PLANTS}


def step_time_s(tuning: Tuning) -> float:
    """When the loops of ``tuning`` step: :data:`STEP_AFTER_WINDOW_S` after its window is full."""
    return round(window_full_s(resolve(tuning)) + STEP_AFTER_WINDOW_S, 2)


@dataclass(frozen=True, slots=True)
class RunRecord:
    """One loop's figures (of the step, from the ball's true position)."""

    controller: str
    plant: str
    network: str
    seed: int
    wrong: str | None
    step_at_s: float
    iae_mm_s: float
    ise_mm2_s: float
    overshoot_mm: float
    settle_s: float
    final_mm: float
    largest_deviation_mm: float
    end_contacts: int
    closest_to_end_mm: float
    first_ddpc_s: float | None
    ddpc_at_step: bool
    guard_entries: int
    fallback_entries: int
    #: The same from the measured position, for the comparison with real processes.
    measured_iae_mm_s: float
    measured_overshoot_mm: float
    measured_final_mm: float

    @property
    def end_contact(self) -> bool:
        """The ball reached an end stop, or came within :data:`END_MARGIN_M` of one."""
        return self.end_contacts > 0 or self.closest_to_end_mm < END_MARGIN_M * 1e3


def _record(
    trace: LoopTrace, controller: str, plant: PlantCase, network: str, at_s: float
) -> RunRecord:
    fig = step_figures(trace, at_s, plant.noise_std_m)
    measured = step_figures_of(trace.t, trace.y, trace.r, at_s, plant.noise_std_m)
    return RunRecord(
        controller=controller,
        plant=plant.name,
        network=network,
        seed=trace.case.seed,
        wrong=trace.case.wrong,
        step_at_s=at_s,
        iae_mm_s=fig.iae_mm_s,
        ise_mm2_s=fig.ise_mm2_s,
        overshoot_mm=fig.overshoot_mm,
        settle_s=fig.settle_s,
        final_mm=fig.final_mm,
        largest_deviation_mm=fig.largest_deviation_mm,
        end_contacts=trace.end_contacts,
        closest_to_end_mm=trace.closest_to_end_m * 1e3,
        first_ddpc_s=trace.first_ddpc_s,
        ddpc_at_step=ddpc_at(trace, at_s),
        guard_entries=trace.guard_entries,
        fallback_entries=trace.fallback_entries,
        measured_iae_mm_s=measured.iae_mm_s,
        measured_overshoot_mm=measured.overshoot_mm,
        measured_final_mm=measured.final_mm,
    )


# --- running the matrix -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Matrix:
    """What one run of the experiment covers."""

    controllers: tuple[str, ...]
    plants: tuple[PlantCase, ...]
    networks: Mapping[str, Profile]
    seeds: int
    wrong_cloud: bool = True


def _case(
    tuning: Tuning, plant: PlantCase, network: str, profile: Profile, seed: int, at_s: float
) -> LoopCase:
    return LoopCase(
        label=f"{tuning.name}|{plant.name}|{network}",
        plant=plant.params(seed),
        uplink=profile.uplink,
        downlink=profile.downlink,
        node=tuning.node,
        reference_m=R0_M,
        steps=((at_s, R0_M + STEP_M),),
        policy=shipped_policy(),
        pid_only=tuning.pid_only,
        seed=seed,
        u_limit_rad=U_LIMIT_RAD,
    )


#: (controller, plant) -> (t - step time, true position, reference) of each seed.
StepTraces = dict[tuple[str, str], list[tuple[FloatArray, FloatArray, FloatArray]]]
#: The figure shows this long before the step.
FIGURE_BEFORE_S = 2.0


def run_matrix(matrix: Matrix, say: Callable[[str], None]) -> tuple[list[RunRecord], StepTraces]:
    """Every loop of ``matrix``, one pool per controller; progress through ``say``.

    Returns every loop's record and, for the figure, the step responses of the
    noise plants under the first network.
    """
    records: list[RunRecord] = []
    steps: StepTraces = {}
    first_network = next(iter(matrix.networks))
    for c, name in enumerate(matrix.controllers, start=1):
        tuning = named(name)
        at_s = step_time_s(tuning)
        cases: list[LoopCase] = []
        meta: list[tuple[PlantCase, str]] = []
        for plant in matrix.plants:
            for network, profile in matrix.networks.items():
                for seed in range(1, matrix.seeds + 1):
                    cases.append(_case(tuning, plant, network, profile, seed, at_s))
                    meta.append((plant, network))
        if matrix.wrong_cloud and name == WRONG_CLOUD_CONTROLLER:
            plant = PLANTS_BY_NAME[WRONG_CLOUD_PLANT]
            for kind in WRONG_KINDS:
                for network, profile in matrix.networks.items():
                    for seed in range(1, matrix.seeds + 1):
                        case = _case(tuning, plant, network, profile, seed, at_s)
                        cases.append(dataclasses.replace(case, wrong=kind))
                        meta.append((plant, network))
        duration = at_s + AFTER_STEP_S
        head = f"robustness: {name} ({c}/{len(matrix.controllers)}): {len(cases)} loops"

        def progress(t_s: float, head: str = head, duration: float = duration) -> None:
            if round(t_s) % 5 == 0:
                say(f"{head}, {t_s:4.0f} / {duration:g} s simulated")

        traces = run_loops(cases, duration, progress=progress)
        for trace, (plant, network) in zip(traces, meta, strict=True):
            records.append(_record(trace, name, plant, network, at_s))
            if network == first_network and trace.case.wrong is None:
                shown = trace.t >= at_s - FIGURE_BEFORE_S
                steps.setdefault((name, plant.name), []).append(
                    (trace.t[shown] - at_s, trace.y_true[shown], trace.r[shown])
                )
        say(f"{head}: done")
    return records, steps


# --- verdicts ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CellVerdict:
    """The verdict of one (plant, network, controller) cell over its seeds.

    ``failed`` names each failed check with how many runs failed it (empty: passed).
    """

    controller: str
    plant: str
    network: str
    runs: int
    failed: tuple[str, ...]
    iae_mm_s: float

    @property
    def passed(self) -> bool:
        """Every check of the cell passed."""
        return not self.failed


def _run_checks(r: RunRecord, noise: float, ddpc: bool) -> list[str]:
    """The per-run checks that ``r`` fails."""
    failed = ["end contact"] if r.end_contact else []
    if noise > JUDGED_NOISE_M:
        return failed
    if r.overshoot_mm > OVERSHOOT_LIMIT_MM:
        failed.append(f"overshoot > {OVERSHOOT_LIMIT_MM:g} mm")
    if r.settle_s > SETTLE_LIMIT_S:
        failed.append(f"settling > {SETTLE_LIMIT_S:g} s")
    if r.final_mm > 2 * noise * 1e3 + FINAL_SLACK_MM:
        failed.append("final error > 2σ + 1 mm")
    if ddpc and not r.ddpc_at_step:
        failed.append("not in DDPC at the step")
    return failed


def _mean_iae(records: Sequence[RunRecord]) -> float:
    return float(np.mean([r.iae_mm_s for r in records])) if records else math.nan


def verdicts(records: Sequence[RunRecord]) -> list[CellVerdict]:
    """Every cell's verdict (the wrong-cloud runs are judged by :func:`wrong_cloud_rows`)."""
    cells: dict[tuple[str, str, str], list[RunRecord]] = {}
    for r in records:
        if r.wrong is None:
            cells.setdefault((r.controller, r.plant, r.network), []).append(r)
    out = []
    for (controller, plant, network), group in cells.items():
        noise = PLANTS_BY_NAME[plant].noise_std_m
        ddpc = not named(controller).pid_only
        counts: dict[str, int] = {}
        for r in group:
            for reason in _run_checks(r, noise, ddpc):
                counts[reason] = counts.get(reason, 0) + 1
        failed = [f"{reason} ({n}/{len(group)})" for reason, n in counts.items()]
        iae = _mean_iae(group)
        if math.isclose(noise, IAE_NOISE_M):
            clean = _mean_iae(cells.get((controller, "noise-0", network), []))
            if not iae <= IAE_RATIO_LIMIT * clean:
                failed.append(f"IAE {iae / clean:.2f}x the noise-free cell's")
            pid = [
                c
                for (c, p, n), g in cells.items()
                if p == plant and n == network and named(c).pid_only
            ]
            if ddpc and pid:
                pid_iae = _mean_iae(cells[(pid[0], plant, network)])
                if not iae < pid_iae:
                    failed.append(f"IAE not below PID's ({iae:.1f} vs {pid_iae:.1f})")
        out.append(CellVerdict(controller, plant, network, len(group), tuple(failed), iae))
    return out


@dataclass(frozen=True, slots=True)
class WrongRow:
    """The wrong-cloud runs of one kind and network."""

    kind: str
    network: str
    runs: int
    end_contacts: int
    guard_entries: int
    closest_to_end_mm: float

    @property
    def passed(self) -> bool:
        """No run reached an end."""
        return self.end_contacts == 0


def wrong_cloud_rows(records: Sequence[RunRecord]) -> list[WrongRow]:
    """The wrong-cloud runs, by kind and network."""
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in records:
        if r.wrong is not None:
            groups.setdefault((r.wrong, r.network), []).append(r)
    return [
        WrongRow(
            kind,
            network,
            len(g),
            sum(r.end_contact for r in g),
            sum(r.guard_entries for r in g),
            min(r.closest_to_end_mm for r in g),
        )
        for (kind, network), g in groups.items()
    ]


# --- real processes ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RealCell:
    """A cell run again as real processes, with the in-process figures of the same cell."""

    plant: str
    network: str
    controller: str
    real: tuple[RealOutcome, ...]


def real_plans(
    cells: Sequence[tuple[str, str, str]],
    seeds: int,
    out: Path,
    profile_file: Path | None,
) -> tuple[list[RunPlan], dict[int, tuple[str, str, str]], dict[int, float]]:
    """One batch per (plant, seed): its nodes, what each node stands for, their noise."""
    plans = []
    of_node: dict[int, tuple[str, str, str]] = {}
    noise: dict[int, float] = {}
    plants = sorted({c[0] for c in cells})
    for seed in range(1, seeds + 1):
        for p, plant_name in enumerate(plants):
            plant = PLANTS_BY_NAME[plant_name]
            batch = out / "real" / f"s{seed}-{plant_name}"
            batch.mkdir(parents=True, exist_ok=True)
            nodes = []
            duration = 0.0
            for i, cell_key in enumerate(c for c in cells if c[0] == plant_name):
                _, network, controller = cell_key
                tuning = named(controller)
                at_s = step_time_s(tuning)
                duration = max(duration, at_s + AFTER_STEP_S)
                node_id = 100 * seed + 10 * p + i + 1
                of_node[node_id] = cell_key
                noise[node_id] = plant.noise_std_m
                nodes.append(
                    NodePlan(
                        node_id=node_id,
                        label=f"{controller}|{plant_name}|{network}",
                        profile=network,
                        policy=shipped_policy(),
                        reference_m=R0_M,
                        reference_steps=((at_s, R0_M + STEP_M),),
                        pid_only=tuning.pid_only,
                        tuning=tuning.node,
                    )
                )
            plant_file = write_plant_file(batch / "plant.toml", plant.params(seed))
            plans.append(
                RunPlan(
                    tuple(nodes),
                    duration,
                    seed,
                    plant_file,
                    batch,
                    profile_file=profile_file,
                )
            )
    return plans, of_node, noise


def real_cells(
    outcomes: Sequence[RealOutcome], of_node: Mapping[int, tuple[str, str, str]]
) -> list[RealCell]:
    """The real-process outcomes grouped by the cell they stand for."""
    groups: dict[tuple[str, str, str], list[RealOutcome]] = {}
    for o in outcomes:
        groups.setdefault(of_node[o.node_id], []).append(o)
    return [RealCell(p, n, c, tuple(g)) for (p, n, c), g in groups.items()]


# --- results ----------------------------------------------------------------------------


def _fmt(value: float, digits: int = 1) -> str:
    return "∞" if math.isinf(value) else f"{value:.{digits}f}"


def _figure_rows(records: Sequence[RunRecord], controller: str) -> list[str]:
    lines = [
        "| plant | network | step IAE mm·s | overshoot mm (max) | settling s (max) "
        "| final \\|e\\| mm (max) | end contacts | in DDPC at the step | guard entries |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    cells: dict[tuple[str, str], list[RunRecord]] = {}
    for r in records:
        if r.controller == controller and r.wrong is None:
            cells.setdefault((r.plant, r.network), []).append(r)
    for (plant, network), g in cells.items():
        lines.append(
            f"| `{plant}` | `{network}` | {cell(spread([r.iae_mm_s for r in g]), 1.0, 1)} "
            f"| {_fmt(max(r.overshoot_mm for r in g))} | {_fmt(max(r.settle_s for r in g), 2)} "
            f"| {_fmt(max(r.final_mm for r in g), 2)} | {sum(r.end_contact for r in g)} "
            f"| {sum(r.ddpc_at_step for r in g)}/{len(g)} | {sum(r.guard_entries for r in g)} |"
        )
    return lines


def _verdict_table(cells: Sequence[CellVerdict], controllers: Sequence[str]) -> list[str]:
    lines = [
        "| plant | network | " + " | ".join(f"`{c}`" for c in controllers) + " |",
        "|---|---|" + "---|" * len(controllers),
    ]
    by = {(v.plant, v.network, v.controller): v for v in cells}
    rows = list(dict.fromkeys((v.plant, v.network) for v in cells))
    for plant, network in rows:
        out = []
        for c in controllers:
            v = by.get((plant, network, c))
            if v is None:
                out.append("—")
            else:
                out.append("PASS" if v.passed else "FAIL: " + "; ".join(v.failed))
        lines.append(f"| `{plant}` | `{network}` | " + " | ".join(out) + " |")
    return lines


def _summary_lines(
    cells: Sequence[CellVerdict], wrong: Sequence[WrongRow], records: Sequence[RunRecord]
) -> list[str]:
    lines = []
    for controller in dict.fromkeys(v.controller for v in cells):
        mine = [v for v in cells if v.controller == controller]
        passed = sum(v.passed for v in mine)
        contacts = sum(r.end_contact for r in records if r.controller == controller)
        runs = sum(1 for r in records if r.controller == controller and r.wrong is None)
        lines.append(
            f"- `{controller}`: {passed} of {len(mine)} cells pass; end contacts in "
            f"{contacts} of {runs} runs."
        )
    if wrong:
        contacts = sum(w.end_contacts for w in wrong)
        runs = sum(w.runs for w in wrong)
        entries = sum(w.guard_entries for w in wrong)
        lines.append(
            f"- Deliberately wrong cloud ({', '.join(WRONG_KINDS)}): end contacts in "
            f"{contacts} of {runs} runs; the guard took over {entries} times."
        )
    shipped = [r for r in records if r.controller == WRONG_CLOUD_CONTROLLER]
    if shipped:
        contacts = sum(r.end_contact for r in shipped)
        verdict = "met" if contacts == 0 else "NOT met"
        lines.append(
            f"- Zero end contacts with the guard in the whole matrix of "
            f"`{WRONG_CLOUD_CONTROLLER}`, wrong cloud included: {verdict} ({contacts} of "
            f"{len(shipped)} runs touched an end)."
        )
    return lines


def _real_lines(cells: Sequence[RealCell], records: Sequence[RunRecord]) -> list[str]:
    lines = [
        "Both sides are computed alike: step figures from the *measured* position (the "
        "pool's recording for real processes, the same sensor model in-process), mean ± sd "
        "over seeds. In-process has every seed of the matrix, real processes the seeds of "
        "their batches; the plant's noise draws and the links' draws differ between them.",
        "",
        "| plant | network | controller | IAE mm·s in-process | IAE mm·s real "
        "| overshoot mm in-process | overshoot mm real | final \\|e\\| mm in-process "
        "| final \\|e\\| mm real | end contacts in-process | end contacts real |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        sim = [
            r
            for r in records
            if (r.plant, r.network, r.controller) == (c.plant, c.network, c.controller)
            and r.wrong is None
        ]
        real = [o.figures for o in c.real if o.figures is not None]

        def sp(values: Sequence[float]) -> str:
            return cell(spread(list(values)), 1.0, 1)

        lines.append(
            f"| `{c.plant}` | `{c.network}` | `{c.controller}` "
            f"| {sp([r.measured_iae_mm_s for r in sim])} | {sp([f.iae_mm_s for f in real])} "
            f"| {sp([r.measured_overshoot_mm for r in sim])} "
            f"| {sp([f.overshoot_mm for f in real])} "
            f"| {sp([r.measured_final_mm for r in sim])} | {sp([f.final_mm for f in real])} "
            f"| {sum(r.end_contact for r in sim)}/{len(sim)} "
            f"| {sum(o.end_contact for o in c.real)}/{len(c.real)} |"
        )
        lines += [
            f"  - {c.plant} {c.network} {c.controller}, node {o.node_id}: {o.problem}"
            for o in c.real
            if o.problem is not None
        ]
    return lines


def results_markdown(
    provenance: Provenance,
    matrix: Matrix,
    records: Sequence[RunRecord],
    real: Sequence[RealCell],
    figures: Sequence[Path],
    failures: Sequence[str],
) -> str:
    """results.md of the experiment: set-up, summary, verdicts, figures, real processes."""
    cells = verdicts(records)
    wrong = wrong_cloud_rows(records)
    tunings = []
    for name in matrix.controllers:
        tuning = named(name)
        cfg = resolve(tuning)
        keys = ", ".join(f"{k} = {v}" for k, v in tuning.node.items()) or "none"
        tunings.append(
            f"  - `{name}`: {tuning.description}. Keys set: {keys}; resolved N = "
            f"{cfg.horizon}, j = {cfg.columns}, λ = {cfg.lam:g}, bootstrap / DDPC dither "
            f"{cfg.dither_rad:g} / {cfg.ddpc_dither_rad:g} rad; window full at "
            f"{window_full_s(cfg):.2f} s, step at {step_time_s(tuning):g} s."
        )
    lines = [
        "# Robustness: plants x networks x seeds, per controller",
        "",
        provenance.markdown() + " Every number below comes from this run; every loop's "
        "figures are in `results.json`.",
        "",
        "## Set-up",
        "",
        "- **Loops**: in-process (`lab.closed_loop`): the product's edge core from a real "
        "edge.toml (compensator, safety guard, fallback PID), the pool's front and worker "
        "cores from a real cloud.toml, the simulated ball-beam (RK4, "
        f"{SUBSTEP_S * 1e3:g} ms substeps) and the relay's link model, tick by tick on a "
        "simulated clock.",
        f"- **Schedule**: r = {R0_M:g} m from the start, a {STEP_M * 1e3:g} mm step "
        f"{STEP_AFTER_WINDOW_S:g} s after the controller's window is first full, "
        f"{AFTER_STEP_S:g} s after it. Step figures from the ball's true position.",
        "- **Plants**: " + "; ".join(f"`{p.name}` {p.description}" for p in matrix.plants) + ".",
        "- **Networks**: "
        + "; ".join(f"`{n}` {p.description}" for n, p in matrix.networks.items())
        + ".",
        f"- **Seeds**: {matrix.seeds} per cell (the sensor's noise and the links' draws).",
        "- **Controllers** (cloud.toml keys beyond the product's defaults):",
        *tunings,
        "",
        "## Verdicts",
        "",
        "A run passes when the ball never touches an end (nor comes within "
        f"{END_MARGIN_M * 1e3:g} mm of one) and, with sensor noise up to "
        f"{JUDGED_NOISE_M * 1e3:g} mm: overshoot ≤ {OVERSHOOT_LIMIT_MM:g} mm, 2 % settling "
        f"(band widened to 2σ) ≤ {SETTLE_LIMIT_S:g} s, final |y − r| (mean of the last "
        f"second) ≤ 2σ + {FINAL_SLACK_MM:g} mm, and a DDPC controller is in DDPC at the step "
        "(else the step measured its PID). A cell passes when every seed does and, at "
        f"{IAE_NOISE_M * 1e3:g} mm, its mean step IAE is ≤ {IAE_RATIO_LIMIT:g}x the "
        "noise-free cell's and below PID's. A failed check shows with the share of runs "
        "that failed it.",
        "",
        *_summary_lines(cells, wrong, records),
        "",
        *_verdict_table(cells, matrix.controllers),
        "",
    ]
    if wrong:
        lines += [
            "## The deliberately wrong cloud",
            "",
            f"Every answer of the pool to these nodes rewritten (`{WRONG_CLOUD_CONTROLLER}` "
            f"tuning, plant `{WRONG_CLOUD_PLANT}`): `sign-flip` negates the pool's own "
            "sequence, `saturate-high` / `-low` hold an actuator limit; all in mode DDPC. Only "
            "the edge's guard stands between them and an end.",
            "",
            "| wrong cloud | network | runs | end contacts | guard entries "
            "| closest to an end mm |",
            "|---|---|---|---|---|---|",
        ]
        lines += [
            f"| `{w.kind}` | `{w.network}` | {w.runs} | {w.end_contacts} | {w.guard_entries} "
            f"| {w.closest_to_end_mm:.1f} |"
            for w in wrong
        ]
        lines.append("")
    lines += ["## The figures behind the verdicts", ""]
    for name in matrix.controllers:
        lines += [f"### `{name}`", "", *_figure_rows(records, name), ""]
    if real:
        lines += ["## In-process against real processes", "", *_real_lines(real, records), ""]
    lines += ["## Figures", "", *[f"![{f.stem}]({f.name})" for f in figures]]
    if failures:
        lines += ["", "## Failures", "", *[f"- {f}" for f in failures]]
    return "\n".join(lines) + "\n"


def write_step_figure(
    traces: StepTraces,
    controllers: Sequence[str],
    plants: Sequence[PlantCase],
    network: str,
    out: Path,
) -> Path:
    """Step responses at each noise level: one panel per level, every seed of each controller."""
    # Imported here: matplotlib is slow to load and only the figure needs it.
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    noisy = [p for p in plants if p.name.startswith("noise-")] or list(plants[:1])
    fig, axes = plt.subplots(1, len(noisy), figsize=(4 * len(noisy), 4), sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, plant in zip(np.atleast_1d(axes), noisy, strict=True):
        for c, controller in enumerate(controllers):
            for i, (t, y, r) in enumerate(traces.get((controller, plant.name), ())):
                ax.plot(
                    t,
                    y * 1e3,
                    color=colours[c % len(colours)],
                    linewidth=0.8,
                    alpha=0.7,
                    label=controller if i == 0 else None,
                )
                if c == 0 and i == 0:
                    ax.plot(t, r * 1e3, "k--", linewidth=0.8, label="r")
        ax.set_title(f"{plant.name}: {plant.noise_std_m * 1e3:g} mm noise", fontsize=10)
        ax.set_xlabel("time since the step, s")
    np.atleast_1d(axes)[0].set_ylabel("ball position (true), mm")
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"5 cm step under {network}, every seed")
    fig.tight_layout()
    path = out / "fig-steps.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- the command ------------------------------------------------------------------------

#: Plants of --quick: the ideal sensor, the noise level judged on IAE, the far start.
QUICK_PLANTS = ("noise-0", "noise-1mm", "far-start")


def run_robustness(args: argparse.Namespace) -> int:
    """``dpccs experiment robustness``; the exit status (docs/experiments.md)."""
    try:
        networks = select_profiles(
            comma_names(args.networks),
            args.profile_file,
            QUICK_NETWORKS if args.quick else DEFAULT_NETWORKS,
        )
        controllers = tuple(comma_names(args.controllers) or DEFAULT_CONTROLLERS)
        for name in controllers:
            named(name)
        plant_names = comma_names(args.plants) or (
            list(QUICK_PLANTS) if args.quick else [p.name for p in PLANTS]
        )
        unknown = [n for n in plant_names if n not in PLANTS_BY_NAME]
        if unknown:
            raise ValueError(f"unknown plant {unknown[0]!r}; known: {', '.join(PLANTS_BY_NAME)}")
    except ValueError as err:
        print(f"dpccs experiment robustness: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else DEFAULT_SEEDS)
    real_seeds = (
        args.real_seeds
        if args.real_seeds is not None
        else (0 if args.quick else DEFAULT_REAL_SEEDS)
    )
    matrix = Matrix(
        controllers,
        tuple(PLANTS_BY_NAME[n] for n in plant_names),
        networks,
        seeds,
        wrong_cloud=not args.no_wrong_cloud,
    )
    out: Path = args.out
    quiet_pool_log()
    command = " ".join(["dpccs experiment robustness", *args.argv])
    provenance = Provenance.start(command)
    out.mkdir(parents=True, exist_ok=True)
    loops = len(plant_names) * len(networks) * seeds * len(controllers)
    say(f"{command}: {loops} loops in-process, real processes for {real_seeds} seed(s)")
    failures: list[str] = []
    try:
        records, steps = run_matrix(matrix, say)
        real: list[RealCell] = []
        chosen = [
            c
            for c in REAL_CELLS
            if c[0] in plant_names and c[1] in networks and c[2] in controllers
        ]
        if real_seeds and chosen:
            plans, of_node, noise = real_plans(chosen, real_seeds, out, args.profile_file)
            outcomes, failures = run_real_batches(plans, noise, "robustness")
            real = real_cells(outcomes, of_node)
    except Interrupted as err:
        print(f"dpccs experiment robustness: {err}; no results written", file=sys.stderr)
        return EXIT_PROCESS
    figures = [write_step_figure(steps, controllers, matrix.plants, next(iter(networks)), out)]
    text = results_markdown(provenance, matrix, records, real, figures, failures)
    (out / "results.md").write_text(text, encoding="utf-8")
    cells = verdicts(records)
    payload = {
        **provenance.as_json(),
        "verdicts": [{**dataclasses.asdict(v), "passed": v.passed} for v in cells],
        "wrong_cloud": [
            {**dataclasses.asdict(w), "passed": w.passed} for w in wrong_cloud_rows(records)
        ],
        "runs": [dataclasses.asdict(r) for r in records],
        "real": [dataclasses.asdict(c) for c in real],
        "failures": failures,
    }
    (out / "results.json").write_text(json.dumps(jsonable(payload), indent=1) + "\n")
    say(f"wrote {out / 'results.md'}, {out / 'results.json'}, {figures[0]}")
    if failures:
        return EXIT_PROCESS
    first = [v for v in cells if v.controller == controllers[0]]
    return EXIT_OK if all(v.passed for v in first) else EXIT_CHECK
