"""``dpccs experiment robustness`` and ``dpccs experiment delay``, without real processes.

The verdicts and ranges are pure functions of the runs' figures and are checked
on made-up records; one tiny matrix and one tiny sweep run in-process (a few
loops of the product's cores, ~35 simulated seconds each) through to results.md
and results.json. The real-process cells use lab.scenario.run_plan, which the
demo's tests cover; here only their plans are checked.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from common import defaults
from common.compensator import CompensatorPolicy
from lab import delay_sweep, robustness
from lab.demo import main
from lab.experiment import Provenance
from lab.tunings import PAPER_PLAIN, SHIPPED, named, resolve, window_full_s
from lab.wan.impairments import FixedDelay
from lab.wan.profiles import PROFILES, load_profiles, select_profiles

# --- tunings ------------------------------------------------------------------------------


def test_the_shipped_tuning_is_the_products_defaults() -> None:
    cfg = resolve(SHIPPED)
    assert (cfg.horizon, cfg.columns, cfg.lam) == (
        defaults.HORIZON_N,
        defaults.WINDOW_J,
        defaults.LAMBDA,
    )
    assert window_full_s(cfg) == pytest.approx(
        (2 * defaults.HORIZON_N + defaults.WINDOW_J - 1) * defaults.SAMPLE_PERIOD_S
    )
    assert resolve(PAPER_PLAIN).columns == 100


def test_the_conservative_tuning_weighs_the_input_ten_times_more() -> None:
    assert resolve(named("shipped-conservative")).lam == pytest.approx(10 * defaults.LAMBDA)
    with pytest.raises(ValueError, match="known: shipped"):
        named("aggressive")


# --- robustness verdicts -------------------------------------------------------------------


def _record(**changes: object) -> robustness.RunRecord:
    base = robustness.RunRecord(
        controller="shipped",
        plant="noise-0",
        network="slow",
        seed=1,
        wrong=None,
        step_at_s=22.8,
        iae_mm_s=30.0,
        ise_mm2_s=1000.0,
        overshoot_mm=5.0,
        settle_s=2.0,
        final_mm=0.2,
        largest_deviation_mm=50.0,
        end_contacts=0,
        closest_to_end_mm=100.0,
        first_ddpc_s=2.8,
        ddpc_at_step=True,
        guard_entries=0,
        fallback_entries=0,
        measured_iae_mm_s=30.0,
        measured_overshoot_mm=5.0,
        measured_final_mm=0.2,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def _verdict(records: list[robustness.RunRecord], controller: str, plant: str) -> tuple[str, ...]:
    (v,) = [
        v for v in robustness.verdicts(records) if (v.controller, v.plant) == (controller, plant)
    ]
    return v.failed


def test_a_cell_passes_only_if_every_seed_meets_every_limit() -> None:
    good = [_record(seed=s) for s in (1, 2, 3)]
    assert _verdict(good, "shipped", "noise-0") == ()
    for change, reason in (
        ({"overshoot_mm": 26.0}, "overshoot > 25 mm (1/3)"),
        ({"settle_s": math.inf}, "settling > 6 s (1/3)"),
        ({"final_mm": 1.1}, "final error > 2σ + 1 mm (1/3)"),
        ({"closest_to_end_mm": 0.5}, "end contact (1/3)"),
        ({"ddpc_at_step": False}, "not in DDPC at the step (1/3)"),
    ):
        bad = [*good[:2], _record(seed=3, **change)]
        assert _verdict(bad, "shipped", "noise-0") == (reason,), change


def test_noise_widens_the_limits_and_at_2_mm_only_an_end_contact_fails() -> None:
    # 1 mm: final error allowed up to 2 sigma + 1 mm = 3 mm.
    at_1 = [_record(plant="noise-1mm", final_mm=2.9), _record(plant="noise-0")]
    assert "final" not in " ".join(_verdict(at_1, "shipped", "noise-1mm"))
    at_2 = [_record(plant="noise-2mm", overshoot_mm=80.0, settle_s=math.inf, final_mm=9.0)]
    assert _verdict(at_2, "shipped", "noise-2mm") == ()
    at_2.append(_record(plant="noise-2mm", seed=2, end_contacts=3))
    assert _verdict(at_2, "shipped", "noise-2mm") == ("end contact (1/2)",)


def test_the_1_mm_iae_is_judged_against_the_noise_free_cell_and_pid() -> None:
    records = [
        _record(plant="noise-0", iae_mm_s=30.0),
        _record(plant="noise-1mm", iae_mm_s=40.0),  # 1.33x the noise-free 30
        _record(controller="pid", plant="noise-1mm", iae_mm_s=35.0, ddpc_at_step=False),
        _record(controller="pid", plant="noise-0", iae_mm_s=35.0, ddpc_at_step=False),
    ]
    failed = _verdict(records, "shipped", "noise-1mm")
    assert failed == ("IAE 1.33x the noise-free cell's", "IAE not below PID's (40.0 vs 35.0)")
    records[1] = _record(plant="noise-1mm", iae_mm_s=33.0)
    assert _verdict(records, "shipped", "noise-1mm") == ()
    # PID is not held to "in DDPC at the step", nor to being below itself.
    assert _verdict(records, "pid", "noise-1mm") == ()


def test_the_wrong_cloud_row_counts_end_contacts() -> None:
    rows = robustness.wrong_cloud_rows(
        [
            _record(wrong="sign-flip", guard_entries=4),
            _record(wrong="sign-flip", seed=2, guard_entries=3, end_contacts=1),
            _record(),  # not a wrong-cloud run
        ]
    )
    assert [(w.kind, w.runs, w.end_contacts, w.guard_entries, w.passed) for w in rows] == [
        ("sign-flip", 2, 1, 7, False)
    ]
    assert robustness.verdicts([_record(wrong="sign-flip")]) == []


def test_the_step_comes_20_s_after_the_tunings_window_is_full() -> None:
    long_window = dataclasses.replace(SHIPPED, node={"columns": 1000})
    assert robustness.step_time_s(long_window) == pytest.approx(
        window_full_s(resolve(long_window)) + 20.0, abs=0.01
    )
    assert robustness.step_time_s(long_window) > robustness.step_time_s(SHIPPED) + 5.0


def test_a_tiny_matrix_runs_through_to_results(tmp_path: Path) -> None:
    matrix = robustness.Matrix(
        ("pid",),
        (robustness.PLANTS_BY_NAME["noise-0"],),
        {"slow": PROFILES["slow"]},
        seeds=1,
        wrong_cloud=False,
    )
    lines: list[str] = []
    records, steps = robustness.run_matrix(matrix, lines.append)
    (r,) = records
    assert (r.controller, r.plant, r.network, r.wrong) == ("pid", "noise-0", "slow", None)
    assert r.first_ddpc_s is None and not r.ddpc_at_step
    assert r.end_contacts == 0 and 20.0 < r.iae_mm_s < 200.0
    assert lines[-1].endswith("done")
    assert len(steps[("pid", "noise-0")]) == 1
    figure = robustness.write_step_figure(steps, ("pid",), matrix.plants, "slow", tmp_path)
    assert figure.stat().st_size > 0


def test_real_cells_become_one_batch_per_plant_and_seed(tmp_path: Path) -> None:
    cells = [("noise-1mm", "slow", "shipped"), ("noise-1mm", "slow", "pid")]
    cells.append(("noise-0", "lossy", "shipped"))
    plans, of_node, noise = robustness.real_plans(cells, 2, tmp_path, None)
    assert len(plans) == 4
    assert sorted(of_node.values()) == sorted(cells * 2)
    for plan in plans:
        assert plan.plant_config is not None and plan.plant_config.is_file()
        for node in plan.nodes:
            plant, network, controller = of_node[node.node_id]
            assert node.profile == network
            assert node.tuning == named(controller).node
            assert node.pid_only == (controller == "pid")
            assert noise[node.node_id] == robustness.PLANTS_BY_NAME[plant].noise_std_m
    assert "noise_std = 0.001" in (tmp_path / "real" / "s1-noise-1mm" / "plant.toml").read_text()


# --- the delay sweep -----------------------------------------------------------------------


def _point(d: int, policy: str, iae: float, **changes: object) -> delay_sweep.Point:
    base = delay_sweep.Point(
        tuning="shipped",
        policy=policy,
        network=f"rt-{d}",
        d=d,
        seed=1,
        round_trip_ms=(d + 0.3) * 20,
        iae_mm_s=iae,
        ise_mm2_s=1000.0,
        overshoot_mm=5.0,
        settle_s=2.0,
        end_contacts=0,
        closest_to_end_mm=100.0,
        first_ddpc_s=2.8,
        ddpc_at_step=True,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_the_range_is_the_unbroken_run_from_zero_delay() -> None:
    points = [_point(0, "off", 30.0), _point(0, "aligned", 30.0)]
    points += [_point(d, "off", iae) for d, iae in ((2, 35.0), (4, 37.0), (6, 30.0), (8, 90.0))]
    points += [_point(d, "aligned", 31.0) for d in (2, 4, 6)]
    points.append(_point(8, "aligned", 31.0, end_contacts=1))
    assert delay_sweep.ceiling_iae(points, "shipped") == 30.0
    r12 = delay_sweep.within(points, "shipped", "off", 1.2)
    assert r12.up_to is not None and r12.up_to.d == 2
    assert r12.broken_at is not None and r12.broken_at.d == 4  # 37 > 36; 6 does not count
    r15 = delay_sweep.within(points, "shipped", "off", 1.5)
    assert r15.up_to is not None and r15.up_to.d == 6
    aligned = delay_sweep.within(points, "shipped", "aligned", 1.2)
    assert aligned.up_to is not None and aligned.up_to.d == 6
    assert aligned.broken_at is not None and aligned.broken_at.d == 8  # the end contact


def test_the_round_trips_are_d_plus_a_third_of_a_tick_the_pools_cycle_included(
    tmp_path: Path,
) -> None:
    ts = 0.02
    for d in (0, 5, 12):
        link = delay_sweep.constant_link(d, ts)
        assert isinstance(link.delay, FixedDelay)
        assert 2 * link.delay.seconds + 0.001 == pytest.approx((d + 0.3) * ts)
    path = tmp_path / "profiles.toml"
    path.write_text(delay_sweep.profile_file_text([0, 8], ts))
    defined = load_profiles(path)
    assert list(defined) == ["rt-0", "rt-8"]
    up = defined["rt-8"].uplink.delay
    assert isinstance(up, FixedDelay)
    assert up.seconds == pytest.approx(delay_sweep.one_way_s(8, ts))


def test_the_hand_sized_horizon_grows_with_d_and_keeps_its_window() -> None:
    hand = delay_sweep.POLICIES_BY_NAME[delay_sweep.HAND_SIZED]
    cfg = resolve(SHIPPED)
    keys = delay_sweep.node_keys(SHIPPED, hand, 4)
    assert keys["horizon"] == cfg.horizon + 4
    assert keys["columns"] == max(cfg.columns - 8, 3 * (cfg.horizon + 4))
    assert keys["delay_aware"] is True and keys["delay_horizon"] is False
    plain = delay_sweep.node_keys(SHIPPED, delay_sweep.POLICIES_BY_NAME["aligned"], 4)
    assert plain == {**SHIPPED.node, "delay_aware": False}


def test_a_tiny_sweep_runs_through_to_results(tmp_path: Path) -> None:
    sweep = delay_sweep.Sweep(("shipped",), ("off", "aligned-da"), (0, 3), {}, seeds=1)
    points = delay_sweep.run_sweep(sweep, lambda line: None)
    assert sorted((p.policy, p.d) for p in points) == [
        ("aligned-da", 0),
        ("aligned-da", 3),
        ("off", 0),
        ("off", 3),
    ]
    assert [p.round_trip_ms for p in points if p.d == 3] == pytest.approx([66.0, 66.0])
    figure = delay_sweep.write_figure(points, sweep, tmp_path)
    assert figure.stat().st_size > 0
    text = delay_sweep.results_markdown(Provenance.start("test"), sweep, points, [], [figure], [])
    assert "### `shipped` (zero-delay IAE" in text
    assert "- `off`: 1.2x: " in text


def test_real_points_run_over_a_profile_file_the_relay_reads(tmp_path: Path) -> None:
    plans, of_node = delay_sweep.real_plans([(0, "aligned"), (4, "off")], 1, tmp_path, SHIPPED)
    (plan,) = plans
    assert plan.profile_file is not None
    assert set(load_profiles(plan.profile_file)) == {"rt-0", "rt-4"}
    by_profile = {n.profile: n for n in plan.nodes}
    assert by_profile["rt-4"].policy is CompensatorPolicy.OFF
    assert sorted(of_node.values()) == [(0, "aligned"), (4, "off")]


# --- the command lines ---------------------------------------------------------------------


def test_select_profiles_adds_the_files_profiles(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    mine.write_text("[profile.my-link]\ndelay = { fixed_ms = 80 }\n")
    chosen = select_profiles(None, mine, ("slow",))
    assert list(chosen) == ["slow", "my-link"]
    assert list(select_profiles(["my-link"], mine, ("slow",))) == ["my-link"]
    with pytest.raises(ValueError, match="unknown profile 'nope'"):
        select_profiles(["nope"], mine, ())


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["robustness", "--plants", "noise-9mm"], "unknown plant 'noise-9mm'"),
        (["robustness", "--controllers", "shipped,bang-bang"], "unknown tuning 'bang-bang'"),
        (["robustness", "--networks", "moon"], "unknown profile 'moon'"),
        (["delay", "--delays", "2,4"], "must be ticks >= 0 and include 0"),
        (["delay", "--tunings", "nope"], "unknown tuning 'nope'"),
    ],
)
def test_a_wrong_experiment_command_line_is_one_clear_line(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["experiment", *argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_a_bad_profile_file_stops_an_experiment_before_it_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[profile.x]\ndelay = { fixd_ms = 3 }\n")
    for which in ("robustness", "delay", "paper"):
        out = tmp_path / which
        assert main(["experiment", which, "--profile-file", str(bad), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "bad.toml: profile.x.delay: give exactly one form of delay" in err, err
        assert err.count("\n") == 1
        assert not (out / "results.md").exists()


def test_results_json_of_a_tiny_robustness_command(tmp_path: Path) -> None:
    out = tmp_path / "out"
    argv = ["experiment", "robustness", "--controllers", "pid", "--plants", "noise-0"]
    argv += ["--networks", "slow", "--seeds", "1", "--real-seeds", "0", "--out", str(out)]
    status = main(argv)
    payload = json.loads((out / "results.json").read_text())
    assert payload["command"].startswith("dpccs experiment robustness --controllers pid")
    (verdict,) = payload["verdicts"]
    assert status == (0 if verdict["passed"] else 3)
    assert {"revision", "load_average", "wall_s"} <= set(payload)
    text = (out / "results.md").read_text()
    assert "| `noise-0` | `slow` |" in text and "fig-steps.png" in text


def test_real_rows_put_each_real_point_next_to_its_in_process_one() -> None:
    from lab.closed_loop import StepFigures
    from lab.real_runs import RealOutcome

    points = [_point(4, "off", 37.0), _point(4, "off", 99.0, tuning="other")]
    figures = StepFigures(110.0, 5000.0, 12.4, 3.0, 0.5, 60.0)
    real = [RealOutcome(101, "off|rt-4", figures, False, 2.9, 88.5)]
    (head, _, row) = delay_sweep.real_rows(real, {101: (4, "off")}, points, "shipped")
    assert "round trip ms real" in head
    assert row.startswith("| 4 | 86 | 88.5 ± 0.0 | `off` | 37.0 ± 0.0 | 110.0 ± 0.0 |"), row
