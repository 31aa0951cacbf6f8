"""A few cells of an in-process experiment again as real processes, to show the two agree.

The in-process sweeps (:mod:`lab.closed_loop`) run the product's pure cores on a
simulated clock. What they leave out (the kernel, UDP, the serial link to the
drive, scheduling on a loaded machine) is what :func:`lab.scenario.run_plan` has:
pool, edge daemons, fake drives on ptys and ``dpccs-wan``. :func:`run_real` runs
one such batch and reads back, for each node, the same step figures
(:func:`lab.closed_loop.step_figures_of`) from the *measured* position in the
pool's recording, so the two sides are computed alike.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

from lab.closed_loop import StepFigures, step_figures_of
from lab.experiment import node_signals
from lab.harness import Interrupted, RunError, TomlValue, write_toml
from lab.plant import BallBeamParams
from lab.scenario import END_MARGIN_M, RunPlan, read_back, run_plan


@dataclass(frozen=True, slots=True)
class RealOutcome:
    """One node of a real-process batch.

    ``figures`` is ``None`` when the recording holds no step (the message is in
    ``problem``); ``end_contact`` counts the drive's end-stop reports or a margin
    to an end below :data:`lab.scenario.END_MARGIN_M`; ``round_trip_ms`` is the
    mean total delay the edge measured.
    """

    node_id: int
    label: str
    figures: StepFigures | None
    end_contact: bool
    switched_to_ddpc_at_s: float | None
    round_trip_ms: float | None
    problem: str | None = None


def write_plant_file(path: Path, params: BallBeamParams) -> Path:
    """``params`` as a plant file (docs/plant.md) for ``dpccs-fake-drive``."""
    document: dict[str, TomlValue] = {"kind": "ball_beam"}
    for f in fields(BallBeamParams):
        value = getattr(params, f.name)
        if isinstance(value, int | float):
            document[f.name] = value
    return write_toml(path, document)


def run_real(plan: RunPlan, noise_std_m: Mapping[int, float]) -> list[RealOutcome]:
    """Run ``plan`` as real processes; each node's figures of its last reference step.

    ``noise_std_m`` gives each node's sensor noise (for the settling band).

    Raises
    ------
    lab.harness.RunError
        A process failed to start, died or did not stop (nothing is left running).
    """
    result = asyncio.run(run_plan(plan, progress=None, announce=False))
    report, rec, summaries = read_back(plan, result)
    ts = report.sample_period_s
    out = []
    for s in summaries:
        contact = bool(s.end_stop_reports) or (
            s.end_margin_m is not None and s.end_margin_m < END_MARGIN_M
        )
        signals = node_signals(rec, s.node_id, ts)
        figures, problem = None, None
        if signals is None or not s.reference_changes_at_s:
            problem = "no reference step in the recording"
        else:
            t, y, r, _ = signals
            try:
                figures = step_figures_of(
                    t, y, r, s.reference_changes_at_s[-1], noise_std_m.get(s.node_id, 0.0)
                )
            except ValueError as err:
                problem = str(err)
        rt = None if s.delay_ms is None else s.delay_ms["mean"]
        out.append(
            RealOutcome(s.node_id, s.label, figures, contact, s.switched_to_ddpc_at_s, rt, problem)
        )
    return out


def run_real_batches(
    plans: Sequence[RunPlan], noise_std_m: Mapping[int, float], name: str
) -> tuple[list[RealOutcome], list[str]]:
    """:func:`run_real` each plan in turn, progress on stderr; outcomes and failures."""
    outcomes: list[RealOutcome] = []
    failures: list[str] = []
    for i, plan in enumerate(plans, start=1):
        print(
            f"{name}: real processes, batch {i}/{len(plans)}: {len(plan.nodes)} nodes, "
            f"{plan.duration_s:g} s",
            file=sys.stderr,
            flush=True,
        )
        try:
            outcomes += run_real(plan, noise_std_m)
        except Interrupted:
            raise  # Ctrl-C stops the whole experiment, not just this batch
        except RunError as err:
            failures.append(f"{plan.out_dir.name}: {err}")
            print(f"{name}: batch {plan.out_dir.name} FAILED: {err}", file=sys.stderr, flush=True)
    return outcomes, failures


def say(line: str) -> None:
    """A progress line of an experiment, on stderr."""
    print(line, file=sys.stderr, flush=True)


def comma_names(text: str | None) -> list[str] | None:
    """``A,B`` of a command-line option as names (None when the option is absent)."""
    return None if text is None else [n.strip() for n in text.split(",") if n.strip()]
