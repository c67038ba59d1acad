"""study calibrate's pieces: statistics of known paths, the emulator, Table I files, refusals."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ngsc import STUDY_ENVIRONMENTS
from ngsc.geometry import TABLE_WORKSPACE
from study.calibration.calibrate import MIN_DC_TRIALS, read_table_one
from study.calibration.fit import (
    Box,
    Statistic,
    _features,
    fit_emulator,
    fit_participant,
    fit_pilot_population,
)
from study.calibration.statistics import STATISTICS, TrialRecord, trial_statistics
from study.errors import CalibrationError
from study.participants.traits import PopulationSpec

REPO = Path(__file__).resolve().parents[2]
cli = CliRunner()


def study_cli(*args: str):
    from study.cli import app

    return cli.invoke(app, list(args))


ENV = STUDY_ENVIRONMENTS["E1"]


def _record(points: np.ndarray, dt: float = 1 / 30, events=(), user=None) -> TrialRecord:
    n = len(points)
    t = np.arange(n) * dt
    v = np.vstack([np.diff(points, axis=0) / dt, [0.0, 0.0]])
    return TrialRecord(
        participant="P01",
        method="DC",
        environment="E1",
        duration_s=float(t[-1]),
        t_s=t,
        x_m=points[:, 0].copy(),
        y_m=points[:, 1].copy(),
        user_xy=v if user is None else user,
        cmd_xy=v,
        events=tuple(events),
    )


def _line(a, b, speed=0.05, dt=1 / 30):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(np.linalg.norm(b - a) / (speed * dt)), 2)
    return a + (b - a) * np.linspace(0, 1, n)[:, None]


def test_statistics_of_a_straight_path_with_a_grasp_and_overshoot() -> None:
    target = ENV.objects[ENV.target_index]
    start = np.array([ENV.start.x_m, ENV.start.y_m])
    goal = np.array([target.x_m, target.y_m])
    u = (goal - start) / np.linalg.norm(goal - start)
    # Straight to 2 cm past the object, back onto it, then a grasp there.
    past = goal + 0.02 * u
    path = np.vstack([_line(start, past), _line(past, goal)[1:]])
    n = len(path)
    t_grasp = (n - 1) / 30
    events = [(0.0, "first_input", ""), (t_grasp, "grasp", '{"object": 0, "target": true}')]
    s = trial_statistics(_record(path, events=events), ENV, TABLE_WORKSPACE, 0.1)
    assert set(s) == set(STATISTICS)
    length = np.linalg.norm(past - start) + 0.02
    assert s["travel_cm"] == pytest.approx(100 * length, rel=1e-3)
    assert s["overshoot_cm"] == pytest.approx(2.0, abs=0.05)
    assert s["approach_deg"] == pytest.approx(0.0, abs=0.5)
    assert s["cruise_cm_s"] == pytest.approx(5.0, rel=0.02)
    assert s["grasp_s"] == pytest.approx(t_grasp)
    assert s["start_s"] == 0.0
    assert s["pause_pct"] == pytest.approx(0.0, abs=1.0)
    assert s["failed_triggers"] == 0
    obstacle = ENV.obstacle
    d = np.hypot(path[:, 0] - obstacle.x_m, path[:, 1] - obstacle.y_m) - obstacle.radius_m
    assert s["proximity_cm"] == pytest.approx(100 * d.min())


def test_border_time_pauses_and_a_side_approach() -> None:
    target = ENV.objects[ENV.target_index]
    start = np.array([ENV.start.x_m, ENV.start.y_m])
    goal = np.array([target.x_m, target.y_m])
    # To the table's edge (x = 0.005), along it, then in to the object from the side.
    edge_a = np.array([0.005, start[1]])
    edge_b = np.array([0.005, goal[1]])
    still = np.repeat(edge_a[None, :], 30, axis=0)
    path = np.vstack([_line(start, edge_a), still, _line(edge_a, edge_b), _line(edge_b, goal)])
    t_grasp = (len(path) - 1) / 30
    events = [(0.0, "first_input", ""), (t_grasp, "grasp", '{"target": true}')]
    s = trial_statistics(_record(path, events=events), ENV, TABLE_WORKSPACE, 0.1)
    straight = trial_statistics(
        _record(_line(start, goal), events=[(0.0, "first_input", ""), (1.0, "grasp", "{}")]),
        ENV,
        TABLE_WORKSPACE,
        0.1,
    )
    assert s["border_pct"] > 20 > straight["border_pct"]
    assert s["pause_pct"] > 5
    assert s["approach_deg"] > 20
    assert s["travel_cm"] > straight["travel_cm"]


def _pick_and_place(to_object: np.ndarray, to_place: np.ndarray) -> dict[str, float]:
    """The statistics of a trial that follows the two legs, grasping and releasing at their ends."""
    path = np.vstack([to_object, to_place[1:]])
    t_grasp, t_release = (len(to_object) - 1) / 30, (len(path) - 1) / 30
    events = [
        (0.0, "first_input", ""),
        (t_grasp, "grasp", '{"object": 0, "target": true}'),
        (t_release, "release", '{"object": 0, "success": true}'),
    ]
    return trial_statistics(_record(path, events=events), ENV, TABLE_WORKSPACE, 0.1)


def _wavy(a: np.ndarray, b: np.ndarray, amplitude: float, wavelength: float = 0.2) -> np.ndarray:
    line = _line(a, b)
    along = np.linalg.norm(line - a, axis=1)
    u = (b - a) / np.linalg.norm(b - a)
    side = np.array([-u[1], u[0]])
    return line + amplitude * np.sin(2 * np.pi * along / wavelength)[:, None] * side


def test_path_shape_statistics() -> None:
    target = ENV.objects[ENV.target_index]
    start = np.array([ENV.start.x_m, ENV.start.y_m])
    obj = np.array([target.x_m, target.y_m])
    place = np.array([ENV.place.x_m, ENV.place.y_m])
    straight = _pick_and_place(_line(start, obj), _line(obj, place))
    assert straight["excess_pct"] == pytest.approx(0.0, abs=0.1)
    assert straight["wiggle_mm"] == pytest.approx(0.0, abs=0.05)
    assert straight["heading_change_deg"] == pytest.approx(0.0, abs=0.1)
    assert straight["approach_turn_deg"] == pytest.approx(0.0, abs=0.1)
    assert straight["arrive_speed_ratio"] == pytest.approx(1.0, abs=0.05)
    # A path that weaves 1.5 cm either side of the straight line, 20 cm a wave.
    wavy = _pick_and_place(_wavy(start, obj, 0.015), _wavy(obj, place, 0.015))
    assert wavy["wiggle_mm"] > 5.0
    assert wavy["heading_change_deg"] > 15.0
    assert wavy["excess_pct"] > 3.0

    # Each goal approached through a point 8 cm out at 60 degrees to the straight way in.
    def via(a: np.ndarray, goal: np.ndarray) -> np.ndarray:
        u = (goal - a) / np.linalg.norm(goal - a)
        c, s_ = np.cos(np.radians(60)), np.sin(np.radians(60))
        point = goal - 0.08 * np.array([c * u[0] - s_ * u[1], s_ * u[0] + c * u[1]])
        return np.vstack([_line(a, point), _line(point, goal)[1:]])

    side = _pick_and_place(via(start, obj), via(obj, place))
    assert side["approach_turn_deg"] > 20.0
    assert side["excess_pct"] > straight["excess_pct"]

    # Braking: the last 6 cm to each goal at a speed falling with the distance left.
    def braking(a: np.ndarray, goal: np.ndarray) -> np.ndarray:
        u = (goal - a) / np.linalg.norm(goal - a)
        brake = goal - 0.06 * u
        d, out = 0.06, [brake]
        while d > 0.002:
            d -= max(0.05 * d / 0.06, 0.002) / 30
            out.append(goal - max(d, 0.0) * u)
        return np.vstack([_line(a, brake), np.array(out)[1:], goal])

    slow = _pick_and_place(braking(start, obj), braking(obj, place))
    assert slow["arrive_speed_ratio"] < 0.4 < straight["arrive_speed_ratio"]


def test_failed_triggers_count_empty_pulls_and_releases_off_the_place() -> None:
    path = _line([0.25, 0.05], [0.25, 0.2])
    events = [
        (0.0, "first_input", ""),
        (0.5, "note", "trigger with no object within 2 cm (nearest 3.1 cm)"),
        (1.0, "note", 'grasp refused, yaw not aligned {"object": 0}'),
        (1.5, "release", '{"object": 0, "success": false}'),
    ]
    s = trial_statistics(_record(path, events=events), ENV, TABLE_WORKSPACE, 0.1)
    assert s["failed_triggers"] == 3
    assert math.isnan(s["grasp_s"])


def test_the_emulator_and_the_participant_fit_recover_a_known_map() -> None:
    # A made-up task: three statistics, smooth in two traits, with noise.
    base = PopulationSpec()
    box = Box.of(base, ["preferred_speed_m_s", "obstacle_margin_m"])
    rng = np.random.default_rng(3)
    u = rng.random((200, 2))

    def truth(uu):
        x = np.atleast_2d(uu)
        return np.column_stack(
            [3 + 2 * x[:, 0], 1 + x[:, 1] + 0.5 * x[:, 0] ** 2, x[:, 0] * x[:, 1]]
        )

    y = truth(u) + rng.normal(0, 0.05, (200, 3))
    stats = [
        Statistic("DC", "duration_s"),
        Statistic("DC", "travel_cm"),
        Statistic("DC", "pause_pct"),
    ]
    emulator = fit_emulator(box, stats, u, y, 4)
    assert np.all(emulator.r2 > 0.9)
    assert emulator.scale == pytest.approx([0.05] * 3, rel=0.3)
    fits = []
    for k, true_u in enumerate([(0.2, 0.7), (0.8, 0.3), (0.5, 0.5)]):
        observed = truth(np.array(true_u))[0]
        fit = fit_participant(emulator, observed, f"P{k}", k)
        assert box.to_unit(fit.values) == pytest.approx(true_u, abs=0.05)
        assert np.all(fit.se > 0)
        fits.append(fit)
    # The population from the moments of a cohort of 40 drawn around a known mean.
    true_mean = np.array([0.06, 0.03])  # speed (m/s), margin (m)
    true_sd = np.array([0.006, 0.006])
    people = true_mean + true_sd * rng.standard_normal((40, 2))
    observed = truth(box.to_unit(people)) + rng.normal(0, 0.05 * np.sqrt(4 / 12), (40, 3))
    fit = fit_pilot_population(emulator, base, observed, np.full((40, 3), 12.0), seed=0)
    got = np.array([fit.population.preferred_speed_m_s.mean, fit.population.obstacle_margin_m.mean])
    assert got == pytest.approx(people.mean(axis=0), rel=0.05)
    assert fit.population.reaction_delay_s == base.reaction_delay_s  # not fitted, untouched
    assert len(fit.predicted) == 3


def test_features_are_the_full_quadratic() -> None:
    f = _features(np.array([[0.5, 0.5, 0.5]]))
    assert f.shape == (1, 1 + 3 + 6)
    assert f[0, 0] == 1 and np.all(f[0, 1:] == 0)


def test_the_paper_table_one_file_reads_back() -> None:
    row = read_table_one(REPO / "protocols" / "ngsc_2020_table1.csv", "DC")
    assert row.participants == 16
    assert row.values == {
        "duration_s": (14.1, 3.5),
        "travel_cm": (163.0, 26.2),
        "proximity_cm": (5.5, 1.8),
    }


@pytest.mark.parametrize(
    ("text", "method", "message"),
    [
        ("method,duration_s_mean\nDC,1\n", "NG", "no row for method 'NG' (rows: DC)"),
        ("method,duration_s_mean,duration_s_sd\nDC,1,x\n", "DC", "needs numbers"),
        (
            "method,duration_s_mean,duration_s_sd,travel_cm_mean,travel_cm_sd,proximity_cm_mean,"
            "proximity_cm_sd\nDC,1,1,1,1,1,0\n",
            "DC",
            "SD > 0",
        ),
        (
            "method,duration_s_mean,duration_s_sd,travel_cm_mean,travel_cm_sd,proximity_cm_mean,"
            "proximity_cm_sd\nDC,1,1,1,1,1,1\n",
            "DC",
            "give --participants",
        ),
    ],
)
def test_a_bad_table_one_file_is_one_line(
    tmp_path: Path, text: str, method: str, message: str
) -> None:
    path = tmp_path / "t.csv"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_table_one(path, method)


def test_calibrate_refuses_a_pilot_without_enough_trials(tmp_path: Path) -> None:
    # One participant, one set: 4 completed DC trials, fewer than a fit needs.
    out = tmp_path / "dry"
    result = study_cli(
        "dry-run",
        "--participants",
        "4",
        "--sets",
        "1",
        "--out",
        str(out),
        "--no-analysis",
        "--workers",
        "1",
        "--allow-unbalanced",
    )
    assert result.exit_code == 0, result.output
    result = study_cli(
        "calibrate", "--db", str(out / "study.db"), "--out", str(tmp_path / "p.toml")
    )
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert f"needs at least {MIN_DC_TRIALS} per participant" in lines[0]
    assert "16 completed direct-control trials from 4 participant(s), 0 of them" in lines[0]
    assert not (tmp_path / "p.toml").exists()

    # Kept traits without assistance leave only the traits of assistance: a pilot (here its
    # --methods) without NG or LB has nothing for them, said before anything is simulated
    kept = tmp_path / "dc.toml"
    kept.write_text("[simulation.population]\npreferred_speed_m_s = { mean = 0.06 }\n")
    db = str(out / "study.db")
    result = study_cli(
        "calibrate", "--db", db, "--methods", "DC,OA", "--direct-control-from", str(kept),
        "--out", str(tmp_path / "p.toml"),
    )  # fmt: skip
    assert result.exit_code == 2, result.output
    line = " ".join(result.output.split())
    assert f"with the traits without assistance kept from {kept}" in line
    assert "(NG, LB); the pilot (--methods DC,OA) has none" in line
    # a population file that `study dry-run --population` would refuse is refused alike
    kept.write_text("[simulation.population]\npreferred_sped = { mean = 0.06 }\n")
    result = study_cli(
        "calibrate", "--db", db, "--direct-control-from", str(kept),
        "--out", str(tmp_path / "p.toml"),
    )  # fmt: skip
    assert result.exit_code != 0
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "unknown trait 'preferred_sped'" in lines[0], result.output
    assert not (tmp_path / "p.toml").exists()


def test_table1_paper_is_the_installed_copy_of_the_papers_table(tmp_path: Path) -> None:
    from study.calibration.calibrate import PAPER_TABLE_ONE

    repo = REPO / "protocols" / "ngsc_2020_table1.csv"
    assert PAPER_TABLE_ONE.read_bytes() == repo.read_bytes()
    # The CLI resolves "paper" to it: a method the paper's table has no row for is refused
    # naming the rows it has.
    result = study_cli(
        "calibrate", "--table1", "paper", "--method", "PF", "--out", str(tmp_path / "p.toml")
    )
    assert result.exit_code == 2, result.output
    assert "has no row for method 'PF' (rows: DC, LB, NG, OA)" in result.output.replace("\n", "")
    assert "ngsc_2020_table1.csv" in result.output
    assert not (tmp_path / "p.toml").exists()


def test_calibrate_needs_one_source(tmp_path: Path) -> None:
    result = study_cli("calibrate", "--out", str(tmp_path / "p.toml"))
    assert result.exit_code == 2
    assert "give one of --db" in result.output
    result = study_cli(
        "calibrate", "--table1", "paper", "--direct-control-from", str(tmp_path / "dc.toml"),
        "--out", str(tmp_path / "p.toml"),
    )  # fmt: skip
    assert result.exit_code == 2
    assert "--direct-control-from goes with --db (a pilot)" in result.output


def test_population_file_is_what_dry_run_reads(tmp_path: Path) -> None:
    from study.calibration.calibrate import Calibration, Check
    from study.calibration.fit import Emulator
    from study.calibration.report import population_toml

    base = PopulationSpec()
    box = Box.of(base, ["preferred_speed_m_s"])
    emulator = Emulator(box, [], np.zeros((3, 0)), np.zeros(0), np.zeros(0), 4)
    cal = Calibration(
        source="pilot.db",
        population=base,
        fitted=("preferred_speed_m_s",),
        methods=["DC"],
        emulators=[emulator],
        check=Check([]),
    )
    text = population_toml(cal)
    table = tomllib.loads(text)["simulation"]["population"]
    assert PopulationSpec.from_mapping(table) == base
    assert "preferred_speed_m_s = {" in text and "# fitted" in text


def test_kept_traits_are_marked_in_the_population_file_and_the_report() -> None:
    from study.calibration.calibrate import Calibration, Check
    from study.calibration.fit import ASSIST_TRAITS, DC_TRAITS, Emulator
    from study.calibration.report import population_toml, report_markdown

    base = PopulationSpec()
    box = Box.of(base, list(ASSIST_TRAITS))
    emulator = Emulator(box, [], np.zeros((6, 0)), np.zeros(0), np.zeros(0), 4)
    cal = Calibration(
        source="pilot.db",
        population=base,
        fitted=ASSIST_TRAITS,
        methods=["DC", "LB", "NG"],
        emulators=[emulator],
        check=Check([]),
        kept_from="dc.toml",
    )
    lines = population_toml(cal).splitlines()
    assert f"# Kept from dc.toml (fitted there): {', '.join(DC_TRAITS)}." in lines
    marks = {line.split(" = ", 1)[0]: line.rsplit("}", 1)[1] for line in lines if " = {" in line}
    assert {t: marks[t] for t in DC_TRAITS} == dict.fromkeys(DC_TRAITS, "  # kept from dc.toml")
    assert {t: marks[t] for t in ASSIST_TRAITS} == dict.fromkeys(ASSIST_TRAITS, "  # fitted")
    assert all(marks[t] == "" for t in marks if t not in DC_TRAITS + ASSIST_TRAITS)
    report = " ".join(report_markdown(cal).split())
    assert "were kept as dc.toml gives them (fitted there, see its report)" in report


def test_a_failed_trial_has_no_statistics() -> None:
    # Table I leaves timeouts out of its metrics; calibration does the same, both sides
    path = _line([0.25, 0.05], [0.25, 0.2])
    record = _record(path, events=[(0.0, "first_input", "")])
    failed = TrialRecord(**{**record.__dict__, "success": False})
    s = trial_statistics(failed, ENV, TABLE_WORKSPACE, 0.1)
    assert all(math.isnan(v) for v in s.values())
    assert not math.isnan(trial_statistics(record, ENV, TABLE_WORKSPACE, 0.1)["travel_cm"])


def test_a_paired_statistic_is_each_participants_difference() -> None:
    from study.calibration.fit import participant_means

    rows = [
        {"participant": "P01", "method": "DC", "travel_cm": 100.0},
        {"participant": "P01", "method": "DC", "travel_cm": 110.0},
        {"participant": "P01", "method": "LB", "travel_cm": 90.0},
        {"participant": "P02", "method": "DC", "travel_cm": 80.0},
        {"participant": "P02", "method": "LB", "travel_cm": float("nan")},
    ]
    stats = [Statistic("LB", "travel_cm", "DC"), Statistic("DC", "travel_cm")]
    codes, means, counts = participant_means(rows, stats)
    assert codes == ["P01", "P02"]
    assert means[0].tolist() == [90.0 - 105.0, 105.0]
    assert math.isnan(means[1, 0]) and means[1, 1] == 80.0
    assert counts.tolist() == [[1, 2], [0, 1]]
    assert str(stats[0]) == "LB-DC.travel_cm"


def test_the_traits_of_assistance_come_from_the_methods_that_predict_the_goal() -> None:
    from study.calibration.fit import ASSIST_TRAITS, DC_TRAITS, goal_methods, traits_for

    assert goal_methods(["DC", "NG", "LB", "OA"]) == ["NG", "LB"]
    assert traits_for(["DC", "NG", "LB", "OA"]) == DC_TRAITS + ASSIST_TRAITS
    assert traits_for(["DC", "LB"]) == DC_TRAITS + ASSIST_TRAITS
    # obstacle avoidance alone tells nothing of them: the DC traits only
    assert traits_for(["DC", "OA"]) == DC_TRAITS
    with pytest.raises(CalibrationError, match="direct-control"):
        traits_for(["NG", "OA"])


def _fake_simulate(pf, trials, *, workers=1, progress=None):
    """Statistics linear in two traits, plus noise fixed by each trial's seed (as a simulated
    trial's noise is): what `refine` must invert."""
    out = []
    for trial in trials:
        noise = np.random.default_rng(list(trial.seed)).normal(0.0, 1.0, 3)
        out.append(_linear_statistics(trial.traits, noise))
        if progress is not None:
            progress(1)
    return out


def _linear_statistics(tr, noise) -> dict[str, float]:
    return {
        "duration_s": 30.0 - 200.0 * tr.preferred_speed_m_s + 0.5 * noise[0],
        "travel_cm": 70.0 + 300.0 * tr.obstacle_margin_m + 2.0 * noise[1],
        "proximity_cm": 90.0 * tr.obstacle_margin_m + 0.2 * noise[2],
    }


def _linear_problem(pf):
    """(traits, statistics, their targets' SEs, start population) of the linear simulation:
    speed 0.06 and margin 0.035 at the start; narrow SDs, so that the bounds do not move the
    cohort's means away from the population's (`test_crn_values_follow_the_sampler` has that)."""
    from study.calibration.fit import Statistic

    names = ("preferred_speed_m_s", "obstacle_margin_m")
    statistics = [Statistic("DC", n) for n in ("duration_s", "travel_cm", "proximity_cm")]
    base = pf.population
    start = replace(
        base,
        preferred_speed_m_s=replace(base.preferred_speed_m_s, sd=0.001),
        obstacle_margin_m=replace(base.obstacle_margin_m, sd=0.001),
    )
    return names, statistics, np.array([0.05, 0.2, 0.02]), start


def test_refine_recovers_the_means_of_a_known_linear_simulation(monkeypatch) -> None:
    from study.calibration import calibrate as C
    from study.calibration.fit import Box
    from study.config.protocol import load_protocol

    monkeypatch.setattr(C, "simulate", _fake_simulate)
    pf = load_protocol(REPO / "protocols" / "ngsc_2020.toml")
    names, statistics, se, start = _linear_problem(pf)
    true_speed, true_margin = 0.05, 0.03
    target = np.array([30 - 200 * true_speed, 70 + 300 * true_margin, 90 * true_margin])
    pop, ref = C.refine(
        pf, start, names, ["DC"], ["E1", "E2"], statistics, target, se, sets=1, seed=3,
        workers=1, progress=lambda what, n: (lambda k: None), bounds=Box.of(start, names),
        participants=8, steps=2,
    )  # fmt: skip
    # Common random numbers make the slopes exact and the antithetic draws make the cohort's
    # mean the population's: the cohort's noise (SD 0.5 s over 2 trials and 8 people) is
    # what is left, the same at every point.
    assert pop.preferred_speed_m_s.mean == pytest.approx(true_speed, abs=1e-3)
    assert pop.obstacle_margin_m.mean == pytest.approx(true_margin, abs=1e-3)
    assert pop.preferred_speed_m_s.sd == start.preferred_speed_m_s.sd  # SDs untouched
    assert ref.path[-1][1] < ref.path[0][1] / 100
    assert ref.trials == (1 + 2 + 2) * 8 * 2
    assert ref.matched == 3
    # The reported SE is the target's noise (0.05 s) and the cohort's own (0.5 s a trial, 16
    # trials) through the slope, 200 s per (m/s): with common random numbers that hold, the
    # slopes have no noise of their own.
    assert ref.se[0] == pytest.approx(math.hypot(0.05, 0.5 / math.sqrt(16)) / 200, rel=0.25)
    # A target no population in the bounds reaches ends at the bound.
    pop, _ = C.refine(
        pf, start, names, ["DC"], ["E1"], statistics, target + np.array([-50.0, 0, 0]), se,
        sets=1, seed=3, workers=1, progress=lambda what, n: (lambda k: None),
        bounds=Box.of(start, names), participants=4, steps=1,
    )  # fmt: skip
    assert pop.preferred_speed_m_s.mean == pytest.approx(start.preferred_speed_m_s.max)


def _chaotic_simulate(pf, trials, *, workers=1, progress=None):
    """`_fake_simulate` whose noise also changes with the traits: a simulation in which a change
    of a trait sends a trial another way, so common random numbers do not cancel its noise."""
    out = []
    for trial in trials:
        tr = trial.traits
        keys = [int(v * 1e9) % 2**31 for v in (tr.preferred_speed_m_s, tr.obstacle_margin_m)]
        noise = np.random.default_rng([*trial.seed, *keys]).normal(0.0, 1.0, 3)
        out.append(_linear_statistics(tr, noise))
    return out


def test_refine_standard_errors_are_the_spread_of_its_estimates(monkeypatch) -> None:
    # 40 pilots (the target drawn from its SEs) each calibrated on its own cohort of 16 from
    # a simulation whose noise a trait's step scrambles: the slopes are noisy, and the SE
    # `refine` reports must be the estimates' spread (within its Monte Carlo error, about
    # 11 % over 40), not the half of it that the slopes taken at their word give.
    from study.calibration import calibrate as C
    from study.calibration.fit import Box
    from study.config.protocol import load_protocol

    monkeypatch.setattr(C, "simulate", _chaotic_simulate)
    pf = load_protocol(REPO / "protocols" / "ngsc_2020.toml")
    names, statistics, se, start = _linear_problem(pf)
    truth = np.array([30 - 200 * 0.05, 70 + 300 * 0.03, 90 * 0.03])
    rng = np.random.default_rng(5)
    estimates, reported = [], []
    for seed in range(40):
        target = truth + se * rng.standard_normal(3)
        pop, ref = C.refine(
            pf, start, names, ["DC"], ["E1", "E2"], statistics, target, se, sets=1, seed=seed,
            workers=1, progress=lambda what, n: (lambda k: None), bounds=Box.of(start, names),
            participants=16, steps=1,
        )  # fmt: skip
        estimates.append([pop.preferred_speed_m_s.mean, pop.obstacle_margin_m.mean])
        reported.append(ref.se)
    spread = np.std(estimates, axis=0, ddof=1)
    ratio = np.mean(reported, axis=0) / spread
    assert np.all((ratio > 0.7) & (ratio < 1.4)), (ratio, spread)
    # the slopes' own SE (inverse normal matrix, no slope noise) is well below the spread
    assert math.hypot(0.05, 0.5 / math.sqrt(32)) / 200 < 0.75 * spread[0]


@pytest.mark.parametrize(
    ("mean", "sd", "lo", "hi", "distribution"),
    [
        (0.1, 0.05, 0.0, 0.5, "normal"),  # a trait near its lower bound: truncation shifts it
        (0.35, 0.15, 0.0, 0.8, "normal"),
        (0.045, 0.015, 0.025, 0.1, "lognormal"),
    ],
)
def test_crn_values_follow_the_sampler(mean, sd, lo, hi, distribution) -> None:
    # The refinement's participants have the traits `TraitDistribution.sample` would draw
    # (redrawn into the bounds), as the pilot's simulated participants had.
    from study.calibration.calibrate import _crn_value
    from study.participants.traits import TraitDistribution

    d = TraitDistribution(mean, sd, lo, hi, distribution)
    rng = np.random.default_rng(0)
    drawn = np.array([d.sample(rng) for _ in range(20000)])
    crn = np.array([_crn_value(d, mean, z) for z in rng.standard_normal(20000)])
    assert crn.min() >= lo and crn.max() <= hi
    assert crn.mean() == pytest.approx(drawn.mean(), abs=3 * drawn.std() / np.sqrt(10000))
    assert np.quantile(crn, [0.1, 0.5, 0.9]) == pytest.approx(
        np.quantile(drawn, [0.1, 0.5, 0.9]), abs=0.05 * sd
    )
    # and move smoothly with the mean for a fixed draw
    values = [_crn_value(d, m, 0.3) for m in np.linspace(mean * 0.9, mean * 1.1, 5)]
    assert np.all(np.diff(values) > 0)


def test_trials_simulated_once_are_not_simulated_again(monkeypatch) -> None:
    """`simulate` keeps what it computed: the same trial of the same protocol is not run twice."""
    from study.calibration import simulate as S
    from study.config.protocol import load_protocol

    pf = load_protocol(REPO / "protocols" / "ngsc_2020.toml")
    people = PopulationSpec().sample_many(2, np.random.default_rng(5))
    pairs = enumerate(zip(people, ("DC", "OA"), strict=True))
    trials = [S.SimTrial(p, m, "E1", (7, i)) for i, (p, m) in pairs]
    runs: list[S.SimTrial] = []
    real_run = S._Simulator.run

    def counted(self, trial):
        runs.append(trial)
        return real_run(self, trial)

    monkeypatch.setattr(S._Simulator, "run", counted)
    S.forget_simulated_trials()
    try:
        first = S.simulate(pf, trials)
        assert runs == trials
        first[0]["duration_s"] = -1.0  # the caller's copy: what is kept stays as simulated
        counted_progress: list[int] = []
        again = S.simulate(pf, [trials[1], trials[0]], progress=counted_progress.append)
        assert runs == trials  # nothing simulated again
        assert sum(counted_progress) == 2
        assert again == [S.simulate(pf, [trials[1]])[0], S.simulate(pf, [trials[0]])[0]]
        assert again[1]["duration_s"] != -1.0
        # another seed, or another protocol, is another trial
        other = replace(trials[0], seed=(7, 9))
        S.simulate(pf, [other])
        assert runs == [*trials, other]
        slower = replace(pf, hash="0" * 64)
        S.simulate(slower, [trials[0]])
        assert runs == [*trials, other, trials[0]]
        # beyond MEMO_TRIALS the least recently used go first
        monkeypatch.setattr(S, "MEMO_TRIALS", 2)
        S.simulate(pf, [trials[1]])  # used again: now the most recent but for the new one
        newest = replace(trials[1], seed=(7, 10))
        S.simulate(pf, [newest])
        assert list(S._MEMO) == [(pf.hash, trials[1]), (pf.hash, newest)]
        S.forget_simulated_trials()
        S.simulate(pf, [trials[1]])
        assert runs[-1] == trials[1]
    finally:
        S.forget_simulated_trials()


def test_kept_workers_serve_the_next_call_and_stop_at_the_blocks_end() -> None:
    """Within `kept_workers` the next `simulate` call runs on the last one's worker processes,
    with the statistics one process gives; a failed call's workers are not kept; at the end
    of the outermost block the workers stop."""
    from study.calibration import simulate as S
    from study.config.protocol import load_protocol

    pf = load_protocol(REPO / "protocols" / "ngsc_2020.toml")
    people = PopulationSpec().sample_many(2 * S._CHUNK + 2, np.random.default_rng(8))
    trials = [S.SimTrial(p, "DC", "E1", (11, i)) for i, p in enumerate(people)]
    half = len(trials) // 2  # each half more than a chunk: the pool's path
    alone = S._simulate(pf, trials, workers=1, progress=None)
    key = (pf.hash, 2)
    with S.kept_workers():
        first = S._simulate(pf, trials[:half], workers=2, progress=None)
        pool = S._KEPT.pools[key]
        workers = dict(pool._processes)
        assert len(workers) == 2
        with S.kept_workers():  # an inner block leaves them to the outer one
            second = S._simulate(pf, trials[half:], workers=2, progress=None)
        assert S._KEPT.pools[key] is pool
        assert dict(pool._processes) == workers  # the same processes, none started
        assert all(p.is_alive() for p in workers.values())
        bad = replace(trials[0], environment="no such environment")
        with pytest.raises(KeyError):
            S._simulate(pf, [bad] * (S._CHUNK + 1), workers=2, progress=None)
        assert key not in S._KEPT.pools
        assert all(not p.is_alive() for p in workers.values())
        third = S._simulate(pf, trials[:half], workers=2, progress=None)
        restarted = dict(S._KEPT.pools[key]._processes)
        assert set(restarted).isdisjoint(workers)
    # repr: the same floats bit for bit, and a statistic without a value (nan) is one
    assert repr(first + second) == repr(alone)
    assert repr(third) == repr(first)
    assert getattr(S._KEPT, "pools", None) is None
    assert all(not p.is_alive() for p in restarted.values())


def test_the_statistics_recorder_gives_the_full_recorders_statistics(monkeypatch) -> None:
    """Calibration's trials keep only what statistics read (`StatisticsRecorder`); every
    method's trials give the statistics of the full recorder's buffer, bit for bit."""
    from study.calibration import simulate as S
    from study.config.protocol import load_protocol
    from study.record.recorder import TrialRecorder

    lean_recorder = S.StatisticsRecorder
    columns = ("t_s", "x_m", "y_m", "user_vx", "user_vy", "cmd_vx", "cmd_vy")

    class Full(TrialRecorder):
        """The full recorder; its record: those columns of its stored rows, and its events."""

        def __init__(self) -> None:
            super().__init__(None, 1)

        def record(self, method, environment, duration_s, *, success=True):
            lean = lean_recorder()
            lean.rows = [tuple(row[c] for c in columns) for row in self.sample_dicts()]
            lean.events = self.events
            return lean.record(method, environment, duration_s, success=success)

    pf = load_protocol(REPO / "protocols" / "ngsc_2020.toml")
    people = PopulationSpec().sample_many(4, np.random.default_rng(12))
    methods = ("DC", "NG", "LB", "OA")
    trials = [
        S.SimTrial(p, m, e, (13, i))
        for i, (p, m, e) in enumerate(zip(people, methods, ("E1", "E2", "E3", "E4"), strict=True))
    ]
    simulator = S._Simulator(pf)
    try:
        lean = [simulator.run(t) for t in trials]
        monkeypatch.setattr(S, "StatisticsRecorder", Full)
        full = [simulator.run(t) for t in trials]
    finally:
        simulator.close()
    assert all(s["duration_s"] > 0 for s in lean)
    assert repr(lean) == repr(full)
    # a step it would not keep is an error, not a gap in the statistics
    monkeypatch.undo()
    recorder = S.StatisticsRecorder()
    recorder.sample(
        t_s=0.0, phase="pick", pose=[0.1, 0.1, 0.0], user=[0.0] * 3, command=[0.0] * 3,
        robot_action=None, alpha=0.0, f_inv=np.eye(2), beliefs=[1.0], grasped=False,
        obstacle_distance_m=0.1, loop_period_s=None,
    )  # fmt: skip
    with pytest.raises(RuntimeError, match="recorded with sample"):
        recorder.record("DC", "E1", 1.0)
