"""``dpccs``: the end-to-end demo and the paper's experiments, on real processes.

``dpccs demo`` starts a cloud pool (``dpccs-cloud``), one WAN + NAT emulator
(``dpccs-wan``) and, per simulated plant, a fake servo drive on a real
pseudo-terminal (``dpccs-fake-drive``) and an edge daemon (``dpccs-edge``)
that talks real UDP to the pool through the emulator. It then plays the
paper's scenario: PID bootstrap, the automatic switch to DDPC once 2N + j
samples exist, and a reference change, every plant with its own reference.
While it runs it prints one progress line per second; at the end a table per
node, and it writes ``recording.rrd`` (the pool's Rerun recording),
``summary.json`` (figures computed from that recording read back) and PNG plots.

``dpccs experiment paper`` runs Section 5 of the paper the same way, one node
per condition in one pool, and writes ``results.md`` with figures.

Exit status: 0 when the run completed and every check passed; 1 when a process
failed to start or died (named with its exit status); 2 for a wrong command
line; 3 when the run completed but a check failed (a node never reached DDPC,
left it, missed the final-error target, or a ball hit an end stop). Nothing
started is left running: each child leads its own process group, gets SIGTERM,
then SIGKILL, and whatever is left in its group is killed, whatever happens.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import defaults
from common.compensator import CompensatorPolicy
from common.config import ConfigError
from lab.delay_sweep import run_delay
from lab.experiment import run_experiment
from lab.harness import RunError
from lab.robustness import run_robustness
from lab.scenario import (
    END_MARGIN_M,
    EXIT_CHECK,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_USAGE,
    FINAL_WINDOW_S,
    NodePlan,
    NodeSummary,
    RunPlan,
    jsonable,
    read_back,
    run_plan,
)
from lab.wan.profiles import PROFILES, load_profiles
from telemetry.analyze import write_plots

#: Plants the demo runs, its length and its delay profile (``make demo``).
DEFAULT_NODES = 3
DEFAULT_DURATION_S = 60.0
DEFAULT_PROFILE = "paper-beijing-17h"
#: The reference change comes at this fraction of the run: the plants then have
#: the rest of it to settle before the final-error window.
REFERENCE_CHANGE_AT = 0.6
#: What the demo checks the final error against (the issue's acceptance).
FINAL_ERROR_LIMIT_M = 0.005
#: Least share of the last stretch a node must spend in DDPC. Not 100 %: over a
#: lossy link the pool bridges a long gap with N samples of PID before it resumes
#: DDPC on the kept predictor, and a run may end inside such a bridge.
DDPC_SHARE_LIMIT = 0.5
#: The references: node i starts at FIRST[i % 3] and changes to SECOND[i % 3]
#: (5 cm steps), inside the 0.4 m beam with room for the transients.
FIRST_REFERENCES_M = (0.20, 0.25, 0.15)
SECOND_REFERENCES_M = (0.25, 0.20, 0.20)

# --- dpccs demo -------------------------------------------------------------------------


def demo_plan(args: argparse.Namespace) -> RunPlan:
    """The nodes of ``dpccs demo``: own references, one change at 60 % of the run."""
    nodes = []
    change_at = round(REFERENCE_CHANGE_AT * args.duration, 1)
    for i in range(args.nodes):
        nodes.append(
            NodePlan(
                node_id=i + 1,
                label="demo",
                profile=args.profile,
                policy=CompensatorPolicy(args.compensator),
                reference_m=FIRST_REFERENCES_M[i % 3],
                reference_steps=((change_at, SECOND_REFERENCES_M[i % 3]),),
                # The shipped delay-aware DDPC needs the aligned compensator at the edge.
                delay_aware=defaults.DDPC_DELAY_AWARE
                and CompensatorPolicy(args.compensator) is CompensatorPolicy.ALIGNED,
            )
        )
    return RunPlan(
        tuple(nodes),
        args.duration,
        args.seed,
        args.plant_config,
        args.out,
        profile_file=args.profile_file,
    )


def _fmt(value: float | None, spec: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(value * scale, spec)


def _text(value: int | None) -> str:
    return "-" if value is None else str(value)


def summary_table(summaries: Sequence[NodeSummary]) -> str:
    """The end-of-run tables: the network as each node saw it, then its control."""
    lines = [
        "network (delay: total, as the edge measured it; loss: ticks without a fresh "
        "sequence / packets the emulator dropped up, down)",
        f"{'node':>4} {'internal (edge)':>21} {'mapped (pool sees)':>21} "
        f"{'delay mean/p99/max ms':>22} {'loss %':>6} {'pkt up/down %':>13}",
    ]
    for s in summaries:
        d, p = s.delay_ms, s.packet_loss
        delay = "-" if d is None else f"{d['mean']:.1f}/{d['p99']:.1f}/{d['max']:.1f}"
        packets = "-" if p is None else f"{p['uplink'] * 100:.2f}/{p['downlink'] * 100:.2f}"
        lines.append(
            f"{s.node_id:>4} {s.internal_tuple or '-':>21} {s.mapped_tuple or '-':>21} "
            f"{delay:>22} {_fmt(s.loss_rate, '.1f', 100):>6} {packets:>13}"
        )
    lines += [
        "",
        "control (step figures from the last reference change to the end; 2 % settling band)",
        f"{'node':>4} {'r m':>11} {'DDPC at':>8} {'DDPC %':>6} {'|y-r| 5 s':>10} {'IAE':>7} "
        f"{'ISE':>8} {'OS mm':>6} {'settle':>7} {'fallb.':>6} {'end mm':>6} {'holds':>5}",
    ]
    for s in summaries:
        refs = " > ".join(f"{r:g}" for r in s.references_m) or "-"
        lines.append(
            f"{s.node_id:>4} {refs:>11} {_fmt(s.switched_to_ddpc_at_s, '.2f'):>7}s "
            f"{_fmt(s.ddpc_share_after_switch, '.1f', 100):>6} "
            f"{_fmt(s.final_abs_error_m, '.2f', 1e3):>8}mm "
            f"{_fmt(s.iae, '.4f'):>7} {_fmt(s.ise, '.5f'):>8} "
            f"{_fmt(s.overshoot_m, '.1f', 1e3):>6} {_fmt(s.settling_time_s, '.2f'):>6}s "
            f"{s.fallback_count:>6} {_fmt(s.end_margin_m, '.1f', 1e3):>6} "
            f"{_text(s.drive_holds):>5}"
        )
    return "\n".join(lines)


def demo_checks(summaries: Sequence[NodeSummary]) -> list[str]:
    """What failed of the demo's acceptance, one line each (empty: all passed)."""
    failed = []
    for s in summaries:
        name = f"node {s.node_id}"
        share = s.ddpc_share_last_5s
        if s.switched_to_ddpc_at_s is None:
            failed.append(f"{name} never switched to DDPC")
        elif share is None or share < DDPC_SHARE_LIMIT:
            failed.append(
                f"{name} was in DDPC for {_fmt(share, '.0f', 100)} % of the last "
                f"{FINAL_WINDOW_S:g} s, not at least {DDPC_SHARE_LIMIT * 100:g} %"
            )
        if s.final_abs_error_m is None or s.final_abs_error_m >= FINAL_ERROR_LIMIT_M:
            failed.append(
                f"{name}: final |y - r| {_fmt(s.final_abs_error_m, '.4f')} m, "
                f"not below {FINAL_ERROR_LIMIT_M} m"
            )
        if s.mapped_tuple is None or s.mapped_tuple == s.internal_tuple:
            failed.append(f"{name}: the pool did not see a NAT-mapped tuple")
        elif s.mapped_tuple != s.emulator_mapped_tuple:
            failed.append(
                f"{name}: the pool saw {s.mapped_tuple}, the emulator mapped "
                f"{s.emulator_mapped_tuple}"
            )
        if s.end_stop_reports or (s.end_margin_m is not None and s.end_margin_m < END_MARGIN_M):
            failed.append(
                f"{name}: the ball reached an end of the beam (closest "
                f"{_fmt(s.end_margin_m, '.1f', 1e3)} mm, {s.end_stop_reports} end-stop reports)"
            )
    return failed


def _viewer(out_dir: Path) -> str | None:
    """Spawn a Rerun viewer for the live run if there is a display; its URL, else None."""
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    recording = out_dir / "recording.rrd"
    if rerun is None:
        print(f"viewer: no 'rerun' command here; after the run open {recording} with it")
        return None
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"viewer: no display; after the run: {rerun} {recording}")
        return None
    # Left running for the user on purpose: it is their window, not part of the run.
    viewer = os.spawnv(os.P_NOWAIT, rerun, [rerun])
    print(f"viewer: started {rerun} (pid {viewer}); it stays open after the run")
    return "rerun+http://127.0.0.1:9876/proxy"


def run_demo(args: argparse.Namespace) -> int:
    """``dpccs demo``; returns the exit status."""
    plan = demo_plan(args)
    if args.viewer:
        plan = dataclasses.replace(plan, connect_url=_viewer(args.out))
    print(
        f"dpccs demo: {args.nodes} plants, {args.duration:g} s, profile {args.profile}, "
        f"compensator {args.compensator}, seed {args.seed}; output in {args.out}/"
    )
    for node in plan.nodes:
        ((at, r),) = node.reference_steps
        print(f"  node {node.node_id}: r = {node.reference_m} m, then {r} m at {at:g} s")
    try:
        result = asyncio.run(run_plan(plan))
    except RunError as err:
        print(f"dpccs demo: error: {err}", file=sys.stderr)
        print(f"dpccs demo: logs of every process in {args.out / 'logs'}/", file=sys.stderr)
        return EXIT_PROCESS
    report, rec, summaries = read_back(plan, result)
    plots = write_plots(report, rec, args.out)
    summary = {
        "profile": args.profile,
        "duration_s": args.duration,
        "recording": str(args.out / "recording.rrd"),
        "compensator": args.compensator,
        "seed": args.seed,
        "plots": [str(p) for p in plots],
        "nodes": [dataclasses.asdict(s) for s in summaries],
        # Per-flow figures are in each node's packet_loss and tuples.
        "wan": {p: {k: v for k, v in w.items() if k != "flows"} for p, w in result.wan.items()},
    }
    (args.out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    print()
    print(summary_table(summaries))
    print(
        f"\nwrote {args.out / 'recording.rrd'}, {args.out / 'summary.json'}, "
        f"{', '.join(p.name for p in plots)}"
    )
    failed = demo_checks(summaries)
    for line in failed:
        print(f"check failed: {line}", file=sys.stderr)
    if not failed:
        print(
            f"all checks passed: every node switched to DDPC and ran in DDPC through the last "
            f"{FINAL_WINDOW_S:g} s, final |y - r| < {FINAL_ERROR_LIMIT_M * 1e3:g} mm, no ball "
            "reached an end of the beam, the pool saw NAT-mapped tuples"
        )
    return EXIT_CHECK if failed else EXIT_OK


# --- command line -----------------------------------------------------------------------


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 50:
        raise argparse.ArgumentTypeError(f"must be 1..50, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``dpccs``."""
    parser = argparse.ArgumentParser(
        prog="dpccs",
        description="Run the whole DPCCS system on this machine: a cloud pool, simulated "
        "ball-beam plants behind edge daemons, and a WAN + NAT emulator between them.",
        epilog="Start with 'dpccs demo' (what 'make demo' runs). docs/demo.md explains the "
        "output; docs/experiments.md the paper's experiments.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = sub.add_parser(
        "demo",
        help="the paper's scenario on K plants, with progress, a table and plots",
        description="Start a cloud pool, K simulated ball-beams (fake drive on a pty + edge "
        "daemon each) and a WAN + NAT emulator, and run the paper's scenario: PID bootstrap, "
        "switch to DDPC once 2N + j samples exist, a reference change at 60 % of the run. "
        "Writes DIR/recording.rrd, DIR/summary.json, DIR/node-<id>.png, DIR/delays.png and "
        "DIR/logs/. Exit status: 0 all checks passed; 1 a process failed; 3 a check failed.",
        epilog="examples:\n"
        "  dpccs demo                              3 plants, 60 s, Beijing 17:00 delays\n"
        "  dpccs demo --profile lossy --nodes 2    5 % bursty loss\n"
        "  dpccs demo --profile outage             a 5 s blackout 20 s in\n"
        "  dpccs demo --compensator off            apply element 0 whatever the delay\n"
        "  dpccs demo --profile-file my.toml       your own link (docs/wan.md, TOML profiles)\n"
        "  dpccs demo --viewer                     watch it live in the Rerun viewer",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_argument(
        "--nodes", type=_count, default=DEFAULT_NODES, metavar="K", help="plants (default: 3)"
    )
    demo.add_argument(
        "--duration",
        type=_positive,
        default=DEFAULT_DURATION_S,
        metavar="S",
        help="seconds of control after the plants start (default: 60)",
    )
    add_profile_arguments(demo)
    demo.add_argument(
        "--plant-config",
        type=Path,
        metavar="FILE",
        help="plant file for every simulated plant (docs/plant.md; default: the paper's ball-beam)",
    )
    demo.add_argument(
        "--compensator",
        default=CompensatorPolicy.ALIGNED.value,
        choices=[p.value for p in CompensatorPolicy],
        help="edge compensator policy (default: %(default)s; 'paper' is tau = [delay/Ts])",
    )
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("demo-out"),
        metavar="DIR",
        help="output directory (default: demo-out/)",
    )
    demo.add_argument(
        "--viewer",
        action="store_true",
        help="open the Rerun viewer and stream the run to it (or say how to open the "
        "recording when there is no display)",
    )
    demo.add_argument(
        "--seed", type=int, default=1, metavar="N", help="seed of the WAN emulator (default: 1)"
    )
    experiment = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiments and write results.md",
        description="Run an experiment on this machine and write DIR/results.md, every number "
        "from that run: the paper's Section 5 (paper), the robustness matrix (robustness) or "
        "the compensator against the round trip (delay). docs/experiments.md explains each.",
    )
    which = experiment.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    paper = which.add_parser(
        "paper",
        help="Section 5: PID, DDPC without and with the compensator, switching",
        description="Reproduce Section 5 of the paper with the simulator in place of the lab's "
        "ball-beam: (a) PID (9.0, 3.0, 7.5) to 0.2 m over the cloud; (b) DDPC without the "
        "compensator; (c) with it (policies paper and aligned, plain and delay-aware DDPC); "
        "(d) a reference change at the switch; each under two of the paper's delay profiles "
        "and the lossy, slow and outage ones, over several seeds, plus the paper's delay "
        "table from one node per paper profile. One pool per batch runs every condition at "
        "once. Writes DIR/results.md (every number from this run), DIR/results.json, "
        "DIR/fig-*.png and DIR/runs/<batch>/ (recording and logs). A batch takes its "
        "duration plus about 4 s; the defaults run 18 batches (about 14 minutes).",
        epilog="examples:\n"
        "  dpccs experiment paper --quick          one seed, 20 s, one profile: a smoke run\n"
        "  dpccs experiment paper                  3 seeds x 6 batches of 40 s (~14 min)\n"
        "  dpccs experiment paper --seeds 5 --out exp5/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    paper.add_argument(
        "--out",
        type=Path,
        default=Path("experiment-out"),
        metavar="DIR",
        help="output directory (default: experiment-out/)",
    )
    paper.add_argument(
        "--seeds", type=_count, metavar="N", help="seeds 1..N (default: 3; 1 with --quick)"
    )
    paper.add_argument(
        "--duration",
        type=_positive,
        metavar="S",
        help="seconds per batch (default: 40; 20 with --quick)",
    )
    paper.add_argument(
        "--quick",
        action="store_true",
        help="a short smoke run: one seed, 20 s, only paper-beijing-17h besides the delay table",
    )
    paper.add_argument(
        "--profile-file",
        type=Path,
        metavar="FILE",
        help="TOML file of your own delay profiles (docs/wan.md): each is compared as one "
        "more profile",
    )
    _robustness_parser(which)
    _delay_parser(which)
    return parser


def _seeds(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 50:
        raise argparse.ArgumentTypeError(f"must be 0..50, got {text}")
    return value


def _robustness_parser(which: Any) -> None:
    robustness = which.add_parser(
        "robustness",
        help="plants x networks x seeds for the shipped DDPC, the paper's plain DDPC and PID: "
        "pass or fail per cell",
        description="Run, in-process (the product's edge and pool cores on a simulated "
        "clock), a matrix of plants (sensor noise 0 / 0.5 / 1 / 2 mm, a ball starting 15 cm "
        "off, a slow rate-limited servo, a lighter and a heavier ball) x networks (two of the "
        "paper's profiles, lossy, slow) x seeds, for each controller tuning, plus a "
        "deliberately wrong cloud that only the edge's guard can survive; then a few cells "
        "again as real processes. Each loop steps the reference by 5 cm 20 s after its "
        "window is full. Writes DIR/results.md (a verdict per cell and the figures behind "
        "it), DIR/results.json, DIR/fig-steps.png and DIR/real/. The full matrix takes "
        "about 10 minutes on a 2-core machine, the real-process cells included. "
        "Exit status: 0 every cell of the first controller passed; 3 one failed; 1 a real "
        "process failed; 2 a wrong command line. docs/experiments.md explains the verdicts.",
        epilog="examples:\n"
        "  dpccs experiment robustness --quick        2 seeds, 3 plants, 2 networks, no real "
        "processes\n"
        "  dpccs experiment robustness                the full matrix, 5 seeds\n"
        "  dpccs experiment robustness --controllers shipped,demo --plants noise-1mm\n"
        "  dpccs experiment robustness --profile-file my.toml --networks my-link",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    robustness.add_argument(
        "--out",
        type=Path,
        default=Path("robustness-out"),
        metavar="DIR",
        help="output directory (default: robustness-out/)",
    )
    robustness.add_argument(
        "--seeds", type=_count, metavar="N", help="seeds per cell (default: 5; 2 with --quick)"
    )
    robustness.add_argument(
        "--controllers",
        metavar="A,B",
        help="named tunings (lab/tunings.py: shipped, paper, pid, demo, and NAME-conservative; "
        "default: shipped,paper,pid); the first is the one the exit status judges",
    )
    robustness.add_argument(
        "--plants",
        metavar="A,B",
        help="plant rows (default: all; noise-0, noise-0.5mm, noise-1mm, noise-2mm, "
        "far-start, slow-servo, light-ball, heavy-ball)",
    )
    robustness.add_argument(
        "--networks",
        metavar="A,B",
        help="delay profiles, built in or from --profile-file (default: paper-beijing-8h, "
        "paper-beijing-17h, lossy, slow, then every profile of --profile-file)",
    )
    robustness.add_argument(
        "--profile-file", type=Path, metavar="FILE", help="TOML file of your own delay profiles"
    )
    robustness.add_argument(
        "--real-seeds",
        type=_seeds,
        metavar="N",
        help="seeds of the real-process cells (default: 2; 0 with --quick; 0: none)",
    )
    robustness.add_argument(
        "--no-wrong-cloud", action="store_true", help="leave out the deliberately wrong cloud"
    )
    robustness.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: 2 seeds, plants noise-0, noise-1mm, far-start, networks "
        "paper-beijing-17h and slow, no real processes",
    )


def _delay_parser(which: Any) -> None:
    delay = which.add_parser(
        "delay",
        help="step IAE, ISE and overshoot against the round trip, per compensator policy",
        description="Sweep the round trip, in-process (the product's edge and pool cores on "
        "a simulated clock): constant round trips (d + 0.3) Ts for d = 0..12, half each way, "
        "and jittered profiles, for the compensator policies off, paper, aligned, aligned + "
        "delay-aware DDPC, and the latter with a hand-sized horizon N + d, for the shipped "
        "tuning and a conservative one (lambda x10); then a few points again as real "
        "processes through dpccs-wan. Writes DIR/results.md (where each policy stays within "
        "1.2x and 1.5x of the zero-delay IAE, computed from the run), DIR/results.json, "
        "DIR/fig-iae-vs-round-trip.png and DIR/real/. The full sweep takes about 10 "
        "minutes on a 2-core machine, the real-process points included. Exit status: 0 done; "
        "1 a real process failed; 2 a wrong command line.",
        epilog="examples:\n"
        "  dpccs experiment delay --quick            d = 0, 4, 8, 12; 2 seeds; slow; no real "
        "processes\n"
        "  dpccs experiment delay                    the full sweep, 5 seeds\n"
        "  dpccs experiment delay --tunings demo --delays 0,2,4,6\n"
        "  dpccs experiment delay --profile-file my.toml",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    delay.add_argument(
        "--out",
        type=Path,
        default=Path("delay-out"),
        metavar="DIR",
        help="output directory (default: delay-out/)",
    )
    delay.add_argument(
        "--seeds", type=_count, metavar="N", help="seeds per point (default: 5; 2 with --quick)"
    )
    delay.add_argument(
        "--tunings",
        metavar="A,B",
        help="named tunings (lab/tunings.py; default: shipped,shipped-conservative); the "
        "real-process points run the first",
    )
    delay.add_argument(
        "--delays",
        metavar="D,D",
        help="round trips in ticks d, (d + 0.3) Ts each; must include 0 (default: 0..12)",
    )
    delay.add_argument(
        "--profiles",
        metavar="A,B",
        help="jittered profiles, built in or from --profile-file (default: "
        "paper-beijing-17h, paper-guangzhou-17h, slow, then every profile of --profile-file)",
    )
    delay.add_argument(
        "--profile-file", type=Path, metavar="FILE", help="TOML file of your own delay profiles"
    )
    delay.add_argument(
        "--real-seeds",
        type=_seeds,
        metavar="N",
        help="seeds of the real-process points (default: 1; 0 with --quick; 0: none)",
    )
    delay.add_argument(
        "--quick",
        action="store_true",
        help="a smoke run: d = 0, 4, 8, 12, 2 seeds, profile slow, no real processes",
    )


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    """``--profile NAME`` and ``--profile-file FILE`` of the demo."""
    parser.add_argument(
        "--profile",
        metavar="NAME",
        help=f"WAN delay/loss profile (default: {DEFAULT_PROFILE}, or the only profile of "
        "--profile-file; 'dpccs-wan --list-profiles' describes each: "
        + ", ".join(sorted(PROFILES))
        + ")",
    )
    parser.add_argument(
        "--profile-file",
        type=Path,
        metavar="FILE",
        help="TOML file of your own delay profiles ([profile.NAME] tables, docs/wan.md); "
        "--profile may then name one of them",
    )


def chosen_profile(name: str | None, path: Path | None, default: str) -> str:
    """The profile ``--profile`` / ``--profile-file`` select, checked before anything starts.

    Without ``name``: the file's only profile, else ``default``.

    Raises
    ------
    ValueError
        The file cannot be read or is invalid, holds several profiles and none was
        named, or no profile has that name (one line, naming the file and the key).
    """
    profiles = dict(PROFILES)
    if path is not None:
        try:
            defined = load_profiles(path)
        except ConfigError as err:
            raise ValueError(str(err)) from None
        profiles.update(defined)
        if name is None and len(defined) > 1:
            raise ValueError(
                f"{path} defines {len(defined)} profiles; choose one with --profile: "
                + ", ".join(defined)
            )
        if name is None:
            name = next(iter(defined))
    name = default if name is None else name
    if name not in profiles:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(profiles)}")
    return name


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.command == "experiment":
        # The results name the command that made them.
        args.argv = argv[argv.index(args.experiment) + 1 :]
        run = {"paper": run_experiment, "robustness": run_robustness, "delay": run_delay}
        return run[args.experiment](args)
    if args.plant_config is not None and not args.plant_config.is_file():
        print(f"dpccs demo: error: no plant file {args.plant_config}", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.profile = chosen_profile(args.profile, args.profile_file, DEFAULT_PROFILE)
    except ValueError as err:
        print(f"dpccs demo: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    return run_demo(args)


if __name__ == "__main__":
    # `python -m lab.demo` (make demo) without arguments is the demo.
    sys.exit(main(sys.argv[1:] or ["demo"]))
