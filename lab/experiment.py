"""``dpccs experiment paper``: Section 5 of the paper on the simulator, over several seeds.

The lab's ball-beam becomes the simulator behind the fake drive, the Internet
becomes ``dpccs-wan``; everything else is the real system (pool, edge daemons,
UDP, ptys), run by :func:`lab.scenario.run_plan`. Each *batch* is one pool
with one node per condition under one delay profile:

=================  ===============================================================
condition          what it reproduces
=================  ===============================================================
``pid``            (a) PID (9.0, 3.0, 7.5) over the cloud, to 0.2 m; no switch
``ddpc-off``       (b) switch to DDPC, no compensator (element 0 applied)
``ddpc-paper``     (c) with the paper's compensator, tau = [delay / Ts]
``ddpc-aligned``   (c) with the aligned compensator (the element for this tick)
``ddpc-aligned-da``  aligned, and the delay-aware DDPC (``delay_aware = true``)
``switch-step``    (d) the reference changes (0.2 to 0.25 m) at the switch
=================  ===============================================================

Every node but ``switch-step`` starts at r = 0.2 m and steps to 0.25 m at 40 %
of the run, so the compensators and controllers are also compared on a step
under DDPC. One more batch per seed puts a node under each of the paper's
eight delay profiles, for the delay table. Seeds change the emulator's draws
and the node ids (which set the phase of the pool's PRBS dither).

Everything in ``results.md`` is computed from this run's recordings, read back
with :mod:`telemetry.analyze`; ``results.json`` holds every node's figures.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common import defaults
from common.compensator import CompensatorPolicy
from lab.harness import Interrupted, RunError
from lab.scenario import (
    COLUMNS_J,
    DDPC_DITHER_RAD,
    DITHER_RAD,
    END_MARGIN_M,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_USAGE,
    HORIZON_N,
    LAMBDA,
    U_LIMIT_RAD,
    NodePlan,
    NodeSummary,
    RunPlan,
    jsonable,
    read_back,
    run_plan,
)
from lab.wan.profiles import PAPER_LOSS_RANGE, PAPER_TABLE, get_profile, select_profiles
from telemetry.analyze import Recording
from telemetry.metrics import delay_stats

FloatArray = npt.NDArray[np.float64]

#: Seconds per batch, and per batch with --quick.
DEFAULT_DURATION_S = 40.0
QUICK_DURATION_S = 20.0
DEFAULT_SEEDS = 3
#: Profiles the controllers are compared under: the paper's quietest and
#: busiest Beijing rows, then the harsher ones.
CONTROL_PROFILES = ("paper-beijing-8h", "paper-beijing-17h", "lossy", "slow", "outage")
QUICK_PROFILES = ("paper-beijing-17h",)
#: The paper's reference, and the step every node but switch-step takes at STEP_AT.
R0_M = 0.2
R1_M = 0.25
STEP_AT = 0.4
#: The switch transient is judged over this long after the switch ...
SWITCH_WINDOW_S = 5.0
#: ... and is over once |y - r| stays below this (2 % of the paper's 0.2 m).
SWITCH_BAND_M = 0.004
#: A step "starts the wrong way" when the ball first moves further than this away
#: from the new reference.
WRONG_WAY_M = 0.005
#: Two means differ when they are further apart than this many combined spreads.
DISTINCT_SPREADS = 1.0


@dataclass(frozen=True, slots=True)
class Condition:
    """One experimental condition: a node's controller, compensator and schedule."""

    label: str
    paper: str
    policy: CompensatorPolicy
    delay_aware: bool = False
    pid_only: bool = False
    step_at_switch: bool = False


CONDITIONS = (
    Condition(
        "pid", "(a) PID (9.0, 3.0, 7.5) over the cloud", CompensatorPolicy.ALIGNED, pid_only=True
    ),
    Condition("ddpc-off", "(b) DDPC without the compensator", CompensatorPolicy.OFF),
    Condition("ddpc-paper", "(c) DDPC, the paper's compensator", CompensatorPolicy.PAPER),
    Condition("ddpc-aligned", "(c) DDPC, aligned compensator", CompensatorPolicy.ALIGNED),
    Condition(
        "ddpc-aligned-da",
        "DDPC, aligned compensator, delay-aware DDPC",
        CompensatorPolicy.ALIGNED,
        delay_aware=True,
    ),
    Condition(
        "switch-step",
        "(d) reference change at the switch",
        CompensatorPolicy.ALIGNED,
        step_at_switch=True,
    ),
)
#: The condition of the delay-table batch's nodes.
DELAY_TABLE = "delay-table"


@dataclass(frozen=True, slots=True)
class Batch:
    """One pool run of the experiment."""

    name: str
    seed: int
    profile: str | None  # None: the delay-table batch (one node per paper profile)
    plan: RunPlan


@dataclass(frozen=True, slots=True)
class Outcome:
    """One node of one batch: its summary and the figures of its switch transient.

    ``switch_*`` cover :data:`SWITCH_WINDOW_S` from the switch to DDPC, or less
    if the reference changes sooner (for the PID-only node, from when it would
    have switched: 2N + j - 1 samples; none for ``switch-step``).
    ``switch_settle_s`` is how long after the switch ``|y - r|`` took to stay
    below :data:`SWITCH_BAND_M` (``None``: not within the window).
    ``wrong_way_m`` is how far the ball first moved *away* from the new reference
    after the last reference change (0: it never did).
    """

    seed: int
    batch: str
    summary: NodeSummary
    switch_iae: float | None
    switch_max_error_m: float | None
    switch_settle_s: float | None
    wrong_way_m: float | None


@dataclass
class Collected:
    """Everything the batches left: outcomes, signals for the figures, failures."""

    outcomes: list[Outcome] = field(default_factory=list)
    #: (profile, condition) -> (t, y, r, u) of the first seed, for the figures.
    signals: dict[tuple[str, str], tuple[FloatArray, ...]] = field(default_factory=dict)
    #: profile -> every total delay measured under it (ms), all seeds ...
    delays: dict[str, list[FloatArray]] = field(default_factory=dict)
    #: ... and the pool's share of it (cloud receive to send, ms).
    cloud: dict[str, list[FloatArray]] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)


# --- the batches ------------------------------------------------------------------------


def write_plant(out: Path) -> Path:
    """The experiment's plant file: the paper's ball-beam, at rest at the reference.

    Resting at r when the PID starts means whatever follows the switch to DDPC is
    the switch's doing, not the end of the PID's own transient.
    """
    path = out / "plant.toml"
    path.write_text(f'kind = "ball_beam"\ninitial_position = {R0_M}\n')
    return path


def batches(
    out: Path,
    seeds: int,
    duration: float,
    profiles: Sequence[str],
    plant: Path,
    profile_file: Path | None = None,
) -> list[Batch]:
    """Every batch of the experiment, in the order they run.

    ``profile_file`` defines profiles beyond the built-in ones (``profiles`` may name them).
    """
    step_at = round(STEP_AT * duration, 1)
    out_batches = []
    for seed in range(1, seeds + 1):
        for p, profile in enumerate(profiles):
            nodes = []
            for c, cond in enumerate(CONDITIONS):
                nodes.append(
                    NodePlan(
                        node_id=100 * seed + 10 * p + c + 1,
                        label=cond.label,
                        profile=profile,
                        policy=cond.policy,
                        reference_m=R0_M,
                        reference_steps=() if cond.step_at_switch else ((step_at, R1_M),),
                        step_at_switch_m=R1_M if cond.step_at_switch else None,
                        delay_aware=cond.delay_aware,
                        pid_only=cond.pid_only,
                    )
                )
            name = f"s{seed}-{profile}"
            plan = RunPlan(
                tuple(nodes), duration, seed, plant, out / "runs" / name, profile_file=profile_file
            )
            out_batches.append(Batch(name, seed, profile, plan))
        delay_nodes = tuple(
            NodePlan(
                node_id=100 * seed + 90 + i + 1,
                label=DELAY_TABLE,
                profile=row.profile_name,
                policy=CompensatorPolicy.ALIGNED,
                reference_m=R0_M,
            )
            for i, row in enumerate(PAPER_TABLE)
        )
        name = f"s{seed}-delays"
        plan = RunPlan(delay_nodes, duration, seed, plant, out / "runs" / name)
        out_batches.append(Batch(name, seed, None, plan))
    return out_batches


def node_signals(rec: Recording, node_id: int, ts: float) -> tuple[FloatArray, ...] | None:
    """``(t, y, r, u)`` of a node on common samples, t from its first sample."""
    got = [rec.quantity(node_id, name) for name in ("y", "r", "u")]
    if any(q is None or q.k is None or q.k.size == 0 for q in got):
        return None
    ks = [q.k for q in got if q is not None and q.k is not None]
    k = ks[0]
    for other in ks[1:]:
        k = np.intersect1d(k, other)
    values = []
    for q in got:
        assert q is not None and q.k is not None
        values.append(q.values[np.searchsorted(q.k, k)])
    t = (k - k[0]) * ts
    return (t.astype(np.float64), *values)


def _switch_figures(
    signals: tuple[FloatArray, ...] | None, switched_at: float | None, changes: Sequence[float]
) -> tuple[float | None, float | None, float | None]:
    """IAE, largest |y - r| and settling after the switch, up to the next reference change.

    The window is :data:`SWITCH_WINDOW_S` long, or ends earlier at a reference change.
    """
    if signals is None or switched_at is None:
        return None, None, None
    t, y, r, _ = signals
    end = min([switched_at + SWITCH_WINDOW_S, *(c for c in changes if c > switched_at)])
    sel = (t >= switched_at) & (t < end)
    if sel.sum() < 2:
        return None, None, None
    e = np.abs(y[sel] - r[sel])
    iae = float(np.trapezoid(e, t[sel]))
    outside = np.flatnonzero(e >= SWITCH_BAND_M)
    if outside.size == 0:
        settle: float | None = 0.0
    elif outside[-1] == e.size - 1:
        settle = None
    else:
        settle = float(t[sel][outside[-1] + 1] - switched_at)
    return iae, float(e.max()), settle


def _wrong_way(signals: tuple[FloatArray, ...] | None, changes: Sequence[float]) -> float | None:
    """How far y moved away from the new reference after the last reference change (m)."""
    if signals is None or not changes:
        return None
    t, y, r, _ = signals
    after = t >= changes[-1]
    if not after.any():
        return None
    y0, target = float(y[after][0]), float(r[after][-1])
    direction = math.copysign(1.0, target - y0)
    return max(0.0, -float(np.min((y[after] - y0) * direction)))


def run_batch(batch: Batch, into: Collected) -> None:
    """Run one batch and add what it left to ``into`` (a failure is recorded, not raised)."""
    started = time.monotonic()
    print(
        f"batch {batch.name}: {len(batch.plan.nodes)} nodes, {batch.plan.duration_s:g} s",
        flush=True,
    )
    try:
        result = asyncio.run(run_plan(batch.plan, progress=None, announce=False))
        _, rec, summaries = read_back(batch.plan, result)
    except Interrupted:
        raise  # Ctrl-C: the whole experiment stops, not just this batch
    except RunError as err:
        into.failures.append(f"{batch.name}: {err}")
        print(f"batch {batch.name}: FAILED: {err}", flush=True)
        return
    ts = rec.sample_period_s or defaults.SAMPLE_PERIOD_S
    nominal_switch = (2 * HORIZON_N + COLUMNS_J - 1) * ts
    for s in summaries:
        signals = node_signals(rec, s.node_id, ts)
        switched = nominal_switch if s.label == "pid" else s.switched_to_ddpc_at_s
        if s.label == "switch-step":
            switched = None  # its reference changes at the switch: the step figures tell
        iae, worst, settle = _switch_figures(signals, switched, s.reference_changes_at_s)
        wrong = _wrong_way(signals, s.reference_changes_at_s)
        into.outcomes.append(Outcome(batch.seed, batch.name, s, iae, worst, settle, wrong))
        if signals is not None and batch.seed == 1 and batch.profile is not None:
            into.signals[(batch.profile, s.label)] = signals
        if s.label == DELAY_TABLE:
            for name, store in (("delay/total", into.delays), ("delay/cloud", into.cloud)):
                q = rec.quantity(s.node_id, name)
                if q is not None:
                    store.setdefault(s.profile, []).append(q.values)
    shares = [s.ddpc_share_last_5s or 0.0 for s in summaries if s.label != "pid"]
    stops = sum(s.end_stop_reports or 0 for s in summaries)
    print(
        f"batch {batch.name}: done in {time.monotonic() - started:.0f} s; DDPC nodes in DDPC "
        f"{min(shares) * 100:.0f}-{max(shares) * 100:.0f} % of the last 5 s; "
        f"end-stop reports {stops}",
        flush=True,
    )


# --- statistics ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Spread:
    """Mean and sample standard deviation of the runs that have a value."""

    n: int
    runs: int
    mean: float | None
    sd: float | None


def spread(values: Sequence[float | None]) -> Spread:
    """The :class:`Spread` of ``values`` (``None`` and non-finite ones left out)."""
    present = [v for v in values if v is not None and math.isfinite(v)]
    if not present:
        return Spread(0, len(values), None, None)
    sd = float(np.std(present, ddof=1)) if len(present) > 1 else 0.0
    return Spread(len(present), len(values), float(np.mean(present)), sd)


def cell(sp: Spread, scale: float = 1.0, digits: int = 2) -> str:
    """``mean ± sd``, with ``(n/runs)`` when some runs had no value."""
    if sp.mean is None or sp.sd is None:
        return f"— (0/{sp.runs})"
    text = f"{sp.mean * scale:.{digits}f} ± {sp.sd * scale:.{digits}f}"
    return text if sp.n == sp.runs else f"{text} ({sp.n}/{sp.runs})"


def compare(a: Spread, b: Spread) -> str:
    """``lower than``, ``higher than`` or ``indistinguishable from``: ``a`` against ``b``.

    Different only if the means are further apart than :data:`DISTINCT_SPREADS`
    times the combined standard deviation (a crude rule for a few seeds).
    """
    if a.mean is None or b.mean is None or a.sd is None or b.sd is None:
        return "not comparable (missing values)"
    margin = DISTINCT_SPREADS * math.hypot(a.sd, b.sd)
    if a.mean < b.mean - margin:
        return "lower than"
    if a.mean > b.mean + margin:
        return "higher than"
    return "indistinguishable from"


def _of(
    outcomes: Sequence[Outcome], profile: str | None = None, label: str | None = None
) -> list[Outcome]:
    return [
        o
        for o in outcomes
        if (profile is None or o.summary.profile == profile)
        and (label is None or o.summary.label == label)
    ]


def _ms(value: float | None) -> float | None:
    return None if value is None else value * 1e3


# --- results.md -----------------------------------------------------------------------------

#: Columns of the controller tables: header, value of an outcome, scale, digits.
_COLUMNS: tuple[tuple[str, str, float, int], ...] = (
    ("switch IAE mm·s", "switch_iae", 1e3, 1),
    ("switch max \\|e\\| mm", "switch_max_error_m", 1e3, 1),
    ("switch settle s", "switch_settle_s", 1.0, 2),
    ("DDPC % after switch", "ddpc_share_after_switch", 100.0, 1),
    ("step IAE mm·s", "iae", 1e3, 1),
    ("step ISE mm²·s", "ise", 1e6, 1),
    ("wrong way mm", "wrong_way_m", 1e3, 1),
    ("overshoot mm", "overshoot_m", 1e3, 1),
    ("settling s", "settling_time_s", 1.0, 2),
    ("final \\|e\\| mm", "final_abs_error_m", 1e3, 2),
    ("fallbacks", "fallback_count", 1.0, 1),
    ("end margin mm", "end_margin_m", 1e3, 1),
)


def _value(o: Outcome, attr: str) -> float | None:
    value = getattr(o, attr) if hasattr(o, attr) else getattr(o.summary, attr)
    return None if value is None else float(value)


def _metric(outcomes: Sequence[Outcome], attr: str) -> Spread:
    return spread([_value(o, attr) for o in outcomes])


def _controller_table(outcomes: Sequence[Outcome], profile: str, labels: Sequence[str]) -> str:
    head = "| condition | " + " | ".join(c[0] for c in _COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(_COLUMNS) + 1)]
    for label in labels:
        group = _of(outcomes, profile, label)
        if not group:
            continue
        cells = [cell(_metric(group, attr), scale, digits) for _, attr, scale, digits in _COLUMNS]
        lines.append(f"| `{label}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _delay_table(collected: Collected) -> list[str]:
    lines = [
        "| profile | paper max / min / mean ms | measured max / min / mean / p99 ms | delays "
        "| in the pool ms | paper loss | packets dropped up / down % "
        "| ticks without a fresh sequence % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in PAPER_TABLE:
        name = row.profile_name
        group = _of(collected.outcomes, name, DELAY_TABLE)
        measured = (
            delay_stats(np.concatenate(collected.delays[name]))
            if name in collected.delays
            else None
        )
        paper = f"{row.max_s * 1e3:.1f} / {row.min_s * 1e3:.1f} / {row.mean_s * 1e3:.1f}"
        got = (
            "—"
            if measured is None
            else f"{measured.max_ms:.1f} / {measured.min_ms:.1f} / {measured.mean_ms:.1f} / "
            f"{measured.p99_ms:.1f}"
        )
        up = spread(
            [o.summary.packet_loss["uplink"] if o.summary.packet_loss else None for o in group]
        )
        down = spread(
            [o.summary.packet_loss["downlink"] if o.summary.packet_loss else None for o in group]
        )
        late = spread([o.summary.loss_rate for o in group])
        lo, hi = PAPER_LOSS_RANGE
        pool = np.concatenate(collected.cloud[name]) if name in collected.cloud else None
        in_pool = "—" if pool is None or pool.size == 0 else f"{float(np.mean(pool)):.1f}"
        lines.append(
            f"| `{name}` | {paper} | {got} | {0 if measured is None else measured.n} "
            f"| {in_pool} | {lo * 100:g}–{hi * 100:g} % (all rows) "
            f"| {cell(up, 100)} / {cell(down, 100)} "
            f"| {cell(late, 100, 1)} |"
        )
    return lines


def _verdict_lines(collected: Collected, profiles: Sequence[str], seeds: int) -> list[str]:
    """The paper's claims, each with what this run measured."""
    out = collected.outcomes
    lines = []
    means = [
        delay_stats(np.concatenate(v)) for k, v in collected.delays.items() if k.startswith("paper")
    ]
    present = [m for m in means if m is not None]
    if present:
        lines.append(
            f'- **Delay** (paper: "the average delay is nearly 0.02 s and the maximum delay is '
            f'less than 0.1 s"). Measured by the edges under the eight paper profiles: means '
            f"{min(m.mean_ms for m in present):.1f}–{max(m.mean_ms for m in present):.1f} ms, "
            f"largest {max(m.max_ms for m in present):.1f} ms. The edge's delay is the emulated "
            "network plus the pool's share (the *in the pool* column: front, worker, back) "
            "and the relay's and the edge's own scheduling on this loaded machine, so every "
            "row comes out a few ms above the paper's mean; the largest values are scheduling "
            "hiccups (the p99 column is the robust figure)."
        )
    paper_delay = [o for o in _of(out, label=DELAY_TABLE) if o.summary.packet_loss]
    if paper_delay:
        drops = [o.summary.packet_loss["uplink"] for o in paper_delay if o.summary.packet_loss]
        drops += [o.summary.packet_loss["downlink"] for o in paper_delay if o.summary.packet_loss]
        late = spread([o.summary.loss_rate for o in paper_delay])
        lines.append(
            f"- **Packet loss** (paper: 0.2–0.6 %). The emulator dropped "
            f"{min(drops) * 100:.2f}–{max(drops) * 100:.2f} % per direction, as its profiles "
            f"prescribe. The share of ticks without a fresh sequence is much higher, "
            f"{cell(late, 100, 1)} %: a sequence that arrives after its tick counts too, and "
            "with a mean round trip near Ts that is every other tick. The compensator exists "
            "for exactly that: the edge walks along the newest sequence."
        )
    pid = _of(out, label="pid")
    if pid:
        finals = _metric(pid, "final_abs_error_m")
        stops = sum(o.summary.end_stop_reports or 0 for o in pid)
        lines.append(
            f'- **(a) PID over the cloud** (paper: feasible, "desirable performance"). Final '
            f"|y − r| {cell(finals, 1e3)} mm over {len(pid)} runs, end-stop reports {stops}. "
            "The paper's PID runs on the cloud here exactly as there (one input per sample, "
            "held across the horizon)."
        )
    for profile in profiles:
        off = _metric(_of(out, profile, "ddpc-off"), "switch_iae")
        pap = _metric(_of(out, profile, "ddpc-paper"), "switch_iae")
        ali = _metric(_of(out, profile, "ddpc-aligned"), "switch_iae")
        da = _metric(_of(out, profile, "ddpc-aligned-da"), "iae")
        plain = _metric(_of(out, profile, "ddpc-aligned"), "iae")
        lines.append(
            f"- `{profile}`: switch IAE with the paper's compensator {cell(pap, 1e3, 1)} mm·s "
            f"is **{compare(pap, off)}** that without it ({cell(off, 1e3, 1)}); aligned "
            f"{cell(ali, 1e3, 1)} is **{compare(ali, pap)}** the paper's. Step IAE of the "
            f"delay-aware DDPC {cell(da, 1e3, 1)} is **{compare(da, plain)}** plain "
            f"DDPC's {cell(plain, 1e3, 1)}."
        )
    off_all = _of(out, label="ddpc-off")
    if off_all:
        worst = _metric(off_all, "switch_max_error_m")
        shakes = worst.mean is not None and worst.mean >= SWITCH_BAND_M
        verdict = (
            "shakes as the paper describes."
            if shakes
            else "**the paper's shakes do not appear here**, and so neither can the "
            "improvement the compensator brings in the paper (the switch columns above)."
        )
        lines.append(
            '- **(b) without the compensator** (paper: "sharp shakes" after the switch, then '
            f"stable at the reference). Largest |y − r| after the switch {cell(worst, 1e3, 1)} "
            f"mm, final |y − r| {cell(_metric(off_all, 'final_abs_error_m'), 1e3)} mm over all "
            f"profiles: {verdict}"
        )
    sw = _of(out, label="ddpc-paper") + _of(out, label="ddpc-aligned")
    if sw:
        lines.append(
            '- **Switching** (paper: "small shakes for nearly 3 seconds", then smooth). With '
            f"a compensator, |y − r| stayed below {SWITCH_BAND_M * 1e3:g} mm after "
            f"{cell(_metric(sw, 'switch_settle_s'))} s (of a {SWITCH_WINDOW_S:g} s window). "
            "The pool blends PID into DDPC over 25 samples (0.5 s), which the paper does not "
            "describe."
        )
    step = _of(out, label="switch-step")
    if step:
        settled = _metric(step, "settling_time_s")
        lines.append(
            '- **(d) reference change at the switch** (paper: "also controlled well"). 2 % '
            f"settling {cell(settled)} s, overshoot {cell(_metric(step, 'overshoot_m'), 1e3, 1)} "
            f"mm, final |y − r| {cell(_metric(step, 'final_abs_error_m'), 1e3)} mm."
        )
    ddpc = [o for o in out if o.summary.label not in ("pid", DELAY_TABLE)]
    if ddpc and pid:
        hit = [o for o in ddpc if _at_an_end(o)]
        where = ", ".join(f"`{o.summary.profile}` `{o.summary.label}` seed {o.seed}" for o in hit)
        pid_hit = sum(1 for o in pid if _at_an_end(o))
        lines.append(
            f"- **The ball on the beam** (not a claim of the paper). {len(hit)} of {len(ddpc)} "
            f"DDPC runs ran the ball to an end of the beam (within {END_MARGIN_M * 1e3:g} mm, "
            f"or an end-stop report){': ' + where if where else ''}; {pid_hit} of "
            f"{len(pid)} PID runs did."
        )
        wrong_d = [o.wrong_way_m for o in ddpc if o.wrong_way_m is not None]
        wrong_p = [o.wrong_way_m for o in pid if o.wrong_way_m is not None]
        cv_d, cv_p = _variation(out, profiles, [c.label for c in CONDITIONS if c.label != "pid"])
        cv_pid, _ = _variation(out, profiles, ["pid"])
        if wrong_d and wrong_p and cv_d and cv_pid:
            lines.append(
                "- **How repeatable a DDPC step is.** "
                f"After the reference change the ball first moved the wrong way by "
                f"{cell(spread(wrong_d), 1e3, 1)} mm under DDPC (largest {max(wrong_d) * 1e3:.0f} "
                f"mm), {cell(spread(wrong_p), 1e3, 1)} mm under PID. Between seeds the step IAE "
                f"of a DDPC condition varies by {min(cv_d) * 100:.0f}–{max(cv_d) * 100:.0f} % "
                f"(sd / mean; median {cv_p * 100:.0f} %), the PID's by at most "
                f"{max(cv_pid) * 100:.0f} %. The pool keeps a {DDPC_DITHER_RAD:g} rad PRBS "
                "dither on during DDPC so that the 2.8 s Hankel window stays exciting at rest "
                "(`ddpc_dither_rad`; the paper has none); the paper's figures show no "
                "wrong-way start."
            )
        # The blackout falls inside the outage profile's step window: leave it out.
        rest = [
            o.wrong_way_m
            for o in ddpc
            if o.wrong_way_m is not None
            and o.summary.label != "switch-step"
            and o.summary.profile != "outage"
        ]
        at_switch = [
            o.wrong_way_m
            for o in ddpc
            if o.wrong_way_m is not None
            and o.summary.label == "switch-step"
            and o.summary.profile != "outage"
        ]
        if rest and at_switch:
            fewer = compare(spread(at_switch), spread(rest)) == "lower than"
            reading = (
                "consistent with the window's excitation deciding it (the bootstrap's dither "
                "is larger than the DDPC's)"
                if fewer
                else "in this run the two do not differ beyond their spread"
            )
            lines.append(
                "- **When a step starts the wrong way.** A step taken at the switch "
                "(`switch-step`), while the window still holds the dithered bootstrap data, "
                f"started the wrong way by more than {WRONG_WAY_M * 1e3:g} mm in "
                f"{sum(w > WRONG_WAY_M for w in at_switch)} of {len(at_switch)} runs (mean "
                f"{cell(spread(at_switch), 1e3, 1)} mm, largest {max(at_switch) * 1e3:.0f} mm); "
                "the same step after seconds at rest (the other DDPC conditions) in "
                f"{sum(w > WRONG_WAY_M for w in rest)} of {len(rest)} (mean "
                f"{cell(spread(rest), 1e3, 1)} mm, largest {max(rest) * 1e3:.0f} mm). By the "
                f"mean ± sd rule: {reading}. Both leave out `outage`, whose blackout falls "
                "inside the step's window."
            )
    if seeds == 1:
        lines.append(
            "- With one seed there is no spread: every difference above counts as one, "
            "which says little. Run without --quick for the comparison that means something."
        )
    return lines


_CAPTURE: dict[str, Any] = {"capture_output": True, "text": True, "check": True}


def _at_an_end(o: Outcome) -> bool:
    margin = o.summary.end_margin_m
    return bool(o.summary.end_stop_reports) or (margin is not None and margin < END_MARGIN_M)


def _variation(
    outcomes: Sequence[Outcome], profiles: Sequence[str], labels: Sequence[str]
) -> tuple[list[float], float]:
    """sd / mean of the step IAE of each (profile, condition), and their median."""
    cvs = []
    for profile in profiles:
        for label in labels:
            sp = _metric(_of(outcomes, profile, label), "iae")
            if sp.mean and sp.sd is not None and sp.n > 1:
                cvs.append(sp.sd / sp.mean)
    return cvs, float(np.median(cvs)) if cvs else 0.0


def git_revision() -> str:
    """Short commit of this checkout, and whether it has uncommitted changes."""
    repo = Path(__file__).resolve().parents[1]
    try:
        git = ["git", "-C", str(repo)]
        head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], **_CAPTURE).stdout
        dirty = subprocess.run([*git, "status", "--porcelain"], **_CAPTURE).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return f"{head.strip()}{' with uncommitted changes' if dirty.strip() else ''}"


@dataclass(frozen=True, slots=True)
class Provenance:
    """Where a results.md came from: the command, the commit, the machine's load, the time.

    Made by :meth:`start` before the run writes anything (afterwards the run's own
    outputs would mark the tree as changed).
    """

    command: str
    revision: str
    started_monotonic: float
    load_at_start: float

    @classmethod
    def start(cls, command: str) -> Provenance:
        """Note the command, this checkout's commit and the load, now."""
        return cls(command, git_revision(), time.monotonic(), os.getloadavg()[0])

    def elapsed_s(self) -> float:
        """Wall-clock seconds since :meth:`start`."""
        return time.monotonic() - self.started_monotonic

    def markdown(self) -> str:
        """The results' first paragraph: command, date, machine, load, commit, wall time."""
        now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
        return (
            f"Produced by `{self.command}` on {now} ({platform.node()}, {os.cpu_count()} "
            f"CPUs, load average {self.load_at_start:.1f} at the start and "
            f"{os.getloadavg()[0]:.1f} at the end; commit {self.revision}), in "
            f"{self.elapsed_s() / 60:.1f} minutes of wall-clock time."
        )

    def as_json(self) -> dict[str, Any]:
        """The same for results.json."""
        return {
            "command": self.command,
            "revision": self.revision,
            "host": platform.node(),
            "cpus": os.cpu_count(),
            "load_average": [self.load_at_start, os.getloadavg()[0]],
            "wall_s": self.elapsed_s(),
        }


def results_markdown(
    collected: Collected,
    *,
    command: str,
    profiles: Sequence[str],
    seeds: int,
    duration: float,
    elapsed_s: float,
    load: tuple[float, float],
    figures: Sequence[Path],
    revision: str,
    profile_file: Path | None = None,
) -> str:
    """``results.md``: set-up, delay table, controller tables, claims, figures, failures.

    ``revision`` is the code's commit as :func:`git_revision` saw it before the run wrote
    anything (afterwards the run's own outputs would mark the tree as changed);
    ``profile_file`` defines the profiles beyond the built-in ones.
    """
    labels = [c.label for c in CONDITIONS]
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    step_at = round(STEP_AT * duration, 1)
    lines = [
        "# The paper's Section 5, reproduced on the simulator",
        "",
        f"Produced by `{command}` on {now} ({platform.node()}, {os.cpu_count()} CPUs, load "
        f"average {load[0]:.1f} at the start and {load[1]:.1f} at the end; commit "
        f"{revision}), in {elapsed_s / 60:.1f} minutes. Every number below comes from "
        "this run: the recordings in `runs/*/recording.rrd`, read back with "
        "`telemetry.analyze`; every node's figures are in `results.json`.",
        "",
        "## Set-up",
        "",
        "- **Plant**: the simulator's nonlinear ball-beam (the paper's parameters, servo, end "
        "stops; noise-free sensor) behind `dpccs-fake-drive` on a pty, one `dpccs-edge` per "
        f"plant, Ts = {defaults.SAMPLE_PERIOD_S * 1e3:g} ms. The ball starts at rest at "
        f"{R0_M:g} m (`plant.toml`), so what follows the switch is the switch's doing.",
        f"- **Cloud**: one `dpccs-cloud` pool per batch. DDPC N = {HORIZON_N}, j = {COLUMNS_J} "
        f"(switch after 2N + j − 1 = {2 * HORIZON_N + COLUMNS_J - 1} samples), λ = {LAMBDA:g}, "
        f"bootstrap PID (9.0, 3.0, 7.5) with a {DITHER_RAD:g} rad PRBS dither (none for "
        f"`pid`), a {DDPC_DITHER_RAD:g} rad PRBS dither during DDPC, inputs within "
        f"±{U_LIMIT_RAD:g} rad.",
        f"- **Schedule**: r = {R0_M:g} m from the start; every condition but `switch-step` steps "
        f"to {R1_M:g} m at {step_at:g} s; `switch-step` steps to {R1_M:g} m as soon as the pool "
        f"reports DDPC. {duration:g} s per batch, {seeds} seed(s); a seed changes the "
        "emulator's draws and the node ids (hence the phase of the dither).",
        "- **Network**: `dpccs-wan` between edges and pool, one NAT per profile. Profiles "
        "compared: " + ", ".join(f"`{p}`" for p in profiles) + "; the delay table has one node "
        "per paper profile in a batch of its own.",
        "- **Conditions**: " + "; ".join(f"`{c.label}` {c.paper}" for c in CONDITIONS) + ".",
        "- **Figures**: *switch* columns cover the "
        f"{SWITCH_WINDOW_S:g} s after the switch, or up to the reference change if that comes "
        "sooner (for `pid`, after the sample it would have switched at; none for "
        "`switch-step`, whose step starts at the switch); *switch settle* is when |y − r| "
        f"stayed below {SWITCH_BAND_M * 1e3:g} "
        "mm. *Step* columns, overshoot and 2 % settling cover the last reference change to the "
        "end; *final* is the mean |y − r| of the last 5 s. Cells are mean ± standard "
        "deviation over seeds, `(n/N)` when only n of N runs had a value (e.g. settled).",
        "",
        "## The paper's delay table, from the recordings",
        "",
        "Total delay as each edge measured it (`delay/total`: send of the sample to receipt of "
        "its sequence on the edge's clock), all seeds pooled.",
        "",
        *_delay_table(collected),
        "",
        "## Controllers and compensators, per profile",
        "",
    ]
    for profile in profiles:
        description = get_profile(profile, profile_file).description
        lines += [f"### `{profile}`", "", description, ""]
        lines += [_controller_table(collected.outcomes, profile, labels), ""]
        if profile == "outage":
            lines += [
                "During the blackout every edge falls back to its local PID, which holds the "
                "reference of the last control sequence it received (the pool's, "
                f"{R1_M:g} m after the step), until the network returns and the pool resumes "
                "(`fig-outage.png`); the step figures include that stretch of PID control.",
                "",
            ]
    lines += ["## Against the paper's claims", "", *_verdict_lines(collected, profiles, seeds), ""]
    lines += [
        "Where this set-up differs from the paper's, and so may explain differences: the "
        "plant is a simulation, not the lab's ball-beam; the network is an emulator fitted to "
        "the paper's min/mean/max (round trips split half per direction); λ and N were chosen "
        "for this plant (the paper gives neither); the pool adds a PRBS dither during the "
        "bootstrap and during DDPC and blends PID into DDPC over 0.5 s; and this machine "
        "runs every process on 2 shared cores, so the edge's tick and the drive "
        "occasionally run late (see `drive_holds` in `results.json`).",
        "",
        "## Figures",
        "",
    ]
    lines += [f"![{f.stem}]({f.name})" for f in figures]
    if collected.failures:
        lines += ["", "## Batches that failed", ""]
        lines += [f"- {f}" for f in collected.failures]
    return "\n".join(lines) + "\n"


# --- figures --------------------------------------------------------------------------------


def write_figures(collected: Collected, out: Path, profiles: Sequence[str]) -> list[Path]:
    """PNG figures: signals per profile (first seed), metrics with spread, delays."""
    # Imported here: matplotlib is slow to load and only the figures need it.
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    written = []
    for profile in profiles:
        fig, (ax_y, ax_u) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
        for cond in CONDITIONS:
            signals = collected.signals.get((profile, cond.label))
            if signals is None:
                continue
            t, y, _, u = signals
            ax_y.plot(t, y, label=cond.label, linewidth=1)
            ax_u.plot(t, u, label=cond.label, linewidth=0.8)
        ref = collected.signals.get((profile, "ddpc-aligned"))
        if ref is not None:
            ax_y.plot(ref[0], ref[2], "k--", linewidth=0.8, label="r")
        ax_y.set_ylabel("y, m")
        ax_u.set_ylabel("u, rad")
        ax_u.set_xlabel("time since the first sample, s")
        ax_y.legend(loc="lower right", fontsize=8)
        fig.suptitle(f"{profile}: every condition, seed 1")
        path = out / f"fig-{profile}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    labels = [c.label for c in CONDITIONS]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    width = 0.8 / max(1, len(profiles))
    for ax, attr, title in (
        (axes[0], "switch_iae", "IAE of the 5 s after the switch"),
        (axes[1], "iae", "IAE after the last reference change"),
    ):
        for i, profile in enumerate(profiles):
            stats = [_metric(_of(collected.outcomes, profile, lab), attr) for lab in labels]
            x = np.arange(len(labels)) + i * width
            ax.bar(
                x,
                [1e3 * (s.mean or 0.0) for s in stats],
                width,
                yerr=[1e3 * (s.sd or 0.0) for s in stats],
                label=profile,
                capsize=2,
            )
        ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels, rotation=20, fontsize=8)
        ax.set_ylabel("mm·s")
        ax.set_title(title)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "fig-metrics.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(11, 4.5))
    names = [row.profile_name for row in PAPER_TABLE]
    data = [
        np.concatenate(collected.delays[n]) if n in collected.delays else np.zeros(0) for n in names
    ]
    ax.boxplot(data, whis=(0, 99), showfliers=False)
    pos = np.arange(1, len(names) + 1)
    ax.plot(pos, [r.mean_s * 1e3 for r in PAPER_TABLE], "r^", label="paper mean")
    ax.plot(pos, [r.max_s * 1e3 for r in PAPER_TABLE], "rv", label="paper max")
    ax.plot(pos, [r.min_s * 1e3 for r in PAPER_TABLE], "r_", markersize=12, label="paper min")
    ax.set_xticks(pos, [n.removeprefix("paper-") for n in names], fontsize=8)
    ax.set_ylabel("total delay, ms (box: quartiles, whiskers: min and p99)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig-delays.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)
    return written


# --- the command ----------------------------------------------------------------------------


def run_experiment(args: argparse.Namespace) -> int:
    """``dpccs experiment paper``; returns the exit status (1 if a batch failed)."""
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else DEFAULT_SEEDS)
    duration = (
        args.duration
        if args.duration is not None
        else (QUICK_DURATION_S if args.quick else DEFAULT_DURATION_S)
    )
    try:
        profiles = list(
            select_profiles(
                None, args.profile_file, QUICK_PROFILES if args.quick else CONTROL_PROFILES
            )
        )
    except ValueError as err:
        print(f"dpccs experiment paper: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    out: Path = args.out
    revision = git_revision()  # before any output lands in the tree
    out.mkdir(parents=True, exist_ok=True)
    command = f"dpccs experiment paper --out {out} --seeds {seeds} --duration {duration:g}"
    command += " --quick" if args.quick else ""
    if args.profile_file is not None:
        command += f" --profile-file {args.profile_file}"
    todo = batches(out, seeds, duration, profiles, write_plant(out), args.profile_file)
    print(f"{command}: {len(todo)} batches of {duration:g} s", flush=True)
    started = time.monotonic()
    load_start = os.getloadavg()[0]
    collected = Collected()
    try:
        for batch in todo:
            run_batch(batch, collected)
    except Interrupted as err:
        print(f"dpccs experiment: {err}; no results written", file=sys.stderr)
        return EXIT_PROCESS
    figures = write_figures(collected, out, profiles)
    text = results_markdown(
        collected,
        command=command,
        profiles=profiles,
        seeds=seeds,
        duration=duration,
        elapsed_s=time.monotonic() - started,
        load=(load_start, os.getloadavg()[0]),
        figures=figures,
        revision=revision,
        profile_file=args.profile_file,
    )
    (out / "results.md").write_text(text, encoding="utf-8")
    rows = []
    for o in collected.outcomes:
        row = dataclasses.asdict(o)
        rows.append({**row.pop("summary"), **row})
    payload = {"command": command, "failures": collected.failures, "nodes": rows}
    (out / "results.json").write_text(json.dumps(jsonable(payload), indent=1) + "\n")
    print(f"wrote {out / 'results.md'}, {out / 'results.json'} and {len(figures)} figures")
    for failure in collected.failures:
        print(f"failed: {failure}", file=sys.stderr)
    return EXIT_PROCESS if collected.failures else EXIT_OK
