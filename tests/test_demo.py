"""``dpccs demo`` end to end: real processes, ptys, UDP through the WAN emulator.

One short run (2 plants, 25 s, the paper's Beijing 17:00 delays) checks the
outputs; two runs in which a child is killed check that the demo says which one
died, exits non-zero and leaves nothing running. Assertions are on what the
demo wrote and on /proc, never on how long anything took; timeouts only stop a
run that would otherwise hang.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lab.demo import DEFAULT_PROFILE, build_parser, chosen_profile, demo_plan, main
from lab.harness import console_script, free_port
from lab.scenario import relay_argv

REPO = Path(__file__).resolve().parents[1]

NODE_KEYS = {
    "node_id",
    "internal_tuple",
    "mapped_tuple",
    "switched_to_ddpc_at_s",
    "final_abs_error_m",
    "iae",
    "ise",
    "overshoot_m",
    "settling_time_s",
    "delay_ms",
    "loss_rate",
    "tau_histogram",
    "fallback_count",
}


def group_members(groups: set[int]) -> list[int]:
    """Live (not zombie) processes whose process group is one of ``groups``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) in groups and fields[0] != "Z":
            found.append(int(entry.name))
    return found


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    out = tmp_path_factory.mktemp("demo")
    argv = [sys.executable, "-m", "lab.demo", "demo", "--nodes", "2", "--duration", "25"]
    argv += ["--profile", "paper-beijing-17h", "--out", str(out)]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    yield out, done.stdout


def test_demo_writes_a_summary_of_every_node(demo_run: tuple[Path, str]) -> None:
    out, _ = demo_run
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert summary["profile"] == "paper-beijing-17h"
    assert summary["duration_s"] == 25
    assert Path(summary["recording"]) == out / "recording.rrd"
    assert [n["node_id"] for n in summary["nodes"]] == [1, 2]
    for node in summary["nodes"]:
        assert set(node) >= NODE_KEYS, NODE_KEYS - set(node)
        # Behind the emulator's NAT the pool sees the mapped tuple, as the emulator made it.
        assert node["mapped_tuple"] != node["internal_tuple"]
        assert node["mapped_tuple"] == node["emulator_mapped_tuple"]
        assert node["switched_to_ddpc_at_s"] is not None
        assert node["mode_at_end"] == "DDPC"
        assert set(node["delay_ms"]) >= {"mean", "min", "max", "p99"}
        assert sum(node["tau_histogram"].values()) > 0
        assert len(node["references_m"]) == 2  # its own reference, then the change
    first = [n["references_m"][0] for n in summary["nodes"]]
    assert len(set(first)) == 2, "each plant has its own reference"


def test_demo_writes_plots_and_a_recording_dpccs_analyze_reads(demo_run: tuple[Path, str]) -> None:
    out, stdout = demo_run
    for name in ("node-1.png", "node-2.png", "delays.png"):
        assert (out / name).stat().st_size > 0
    assert "all checks passed" in stdout
    # Progress lines show each node's mode and |y - r| (the pool's status carries y).
    assert re.search(r"\| n1 DDPC +\d+\.\dmm \| n2 DDPC +\d+\.\dmm", stdout), stdout[-2000:]
    analyzed = subprocess.run(
        [console_script("dpccs-analyze"), str(out / "recording.rrd"), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert analyzed.returncode == 0, analyzed.stderr
    report = json.loads(analyzed.stdout)
    assert [n["node_id"] for n in report["nodes"]] == [1, 2]


@pytest.mark.parametrize("victim", ["edge-1", "pool"])
def test_a_killed_child_fails_the_demo_and_nothing_is_left(tmp_path: Path, victim: str) -> None:
    argv = [sys.executable, "-m", "lab.demo", "demo", "--nodes", "1", "--duration", "60"]
    argv += ["--out", str(tmp_path)]
    demo = subprocess.Popen(
        argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert demo.stdout is not None
    pids: dict[str, int] = {}
    try:
        for line in demo.stdout:  # "started <name>: pid <pid>", the edges last
            if line.startswith("started "):
                name, _, pid = line.removeprefix("started ").partition(": pid ")
                pids[name] = int(pid)
            if "edge-1" in pids:
                break
        assert {"pool", "edge-1", "drive-1"} <= set(pids), pids
        os.kill(pids[victim], signal.SIGKILL)
        rest, err = demo.communicate(timeout=60)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 1, rest + err
    assert f"{victim} (pid {pids[victim]}) killed by SIGKILL" in err
    # Every child led its own process group (the pool's workers are in the pool's).
    assert group_members(set(pids.values())) == []


def test_the_demo_defaults_and_the_experiment_help() -> None:
    args = build_parser().parse_args(["demo"])
    assert (args.nodes, args.duration, args.profile_file) == (3, 60.0, None)
    assert chosen_profile(args.profile, args.profile_file, DEFAULT_PROFILE) == "paper-beijing-17h"
    assert (args.compensator, args.out) == ("aligned", Path("demo-out"))
    helped = subprocess.run(
        [console_script("dpccs"), "experiment", "paper", "--help"], capture_output=True, text=True
    )
    assert helped.returncode == 0 and "--quick" in helped.stdout


def test_a_bad_profile_file_is_refused_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[profile.mine]\ndelay = { fixed_ms = -5 }\n")
    two = tmp_path / "two.toml"
    two.write_text('[profile.a]\ndelay = { fixed_ms = 5 }\n[profile.b]\nbase = "a"\n')
    for argv, message in (
        (["--profile-file", str(bad)], "bad.toml: profile.mine.delay"),
        (["--profile-file", str(tmp_path / "none.toml")], "none.toml: cannot read"),
        (["--profile-file", str(two)], "defines 2 profiles; choose one with --profile: a, b"),
        (["--profile-file", str(two), "--profile", "c"], "unknown profile 'c'"),
        (["--profile", "moon"], "unknown profile 'moon'"),
    ):
        assert main(["demo", *argv, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("dpccs demo: error: ") and message in err, err
        assert err.count("\n") == 1
        assert not (tmp_path / "out").exists()  # refused before anything started


def test_the_demo_hands_its_profile_file_to_the_wan_emulator(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    mine.write_text(
        '[profile.my-link]\ndescription = "mine"\ndelay = { low_ms = 75, high_ms = 95 }\n'
    )
    args = build_parser().parse_args(["demo", "--profile-file", str(mine), "--out", str(tmp_path)])
    args.profile = chosen_profile(args.profile, args.profile_file, DEFAULT_PROFILE)
    assert args.profile == "my-link"  # the file's only profile
    plan = demo_plan(args)
    assert {n.profile for n in plan.nodes} == {"my-link"}
    # The emulator the run would start, started for real: it must know the file's profile.
    argv = relay_argv(plan, "my-link", 0, free_port())
    done = subprocess.run([*argv, "--duration", "0.2"], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("inside 127.0.0.1:")
    summary = json.loads(done.stderr.rsplit("summary ", 1)[1])
    assert summary["profile"] == "my-link"
