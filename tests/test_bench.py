import json

import pytest

from bearing_formation.diagrams import bench
from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.generated_team import (
    MIN_GAP,
    follower_kinds,
    generated_team,
    start_gaps,
)
from bearing_formation.systems.mpc.follower import StepRecorder


RUN_BENCH = bench.run_bench


def _tiny_report(**changes):
    """The whole bench at tiny settings: shapes and sanity, not speed."""
    settings = dict(steps=30, duration=0.02, scaling_duration=0.01,
                    solver_steps=3, baseline_steps=3,
                    backends=("riccati", "clarabel"))
    settings.update(changes)
    return RUN_BENCH(**settings)


@pytest.fixture(scope="module")
def report():
    return _tiny_report()


def _positive_float(value):
    return isinstance(value, float) and value > 0


def test_bench_report_keeps_todays_keys(report):
    for kind in ("quadrotor", "unicycle"):
        row = report["mpc_step_ms"][kind]
        for key in ("median", "p95", "max", "linearize_median",
                    "solve_median", "qp_iterations_median"):
            assert key in row
        assert row["steps"] == 30 and row["jacobian_interval"] == 10
        assert 0 < row["median"] <= row["p95"] <= row["max"]
        assert report["baseline_step_ms"][kind]["steps"] == 3
        assert report["baseline_step_ms"][kind]["median"] > 0
        assert report["speedup_vs_baseline"][kind] > 0
    team = report["team"]
    assert set(team) >= {"sim_s", "wall_s", "realtime_factor",
                         "peak_rss_mb", "mpc_step_ms", "mpc_failures"}
    assert team["sim_s"] == 0.02 and team["peak_rss_mb"] > 0
    assert report["machine"]["cores"] >= 1


def test_full_rti_replays_the_same_problems_every_step(report):
    for kind in ("quadrotor", "unicycle"):
        row = report["full_rti"][kind]
        assert set(row) >= {"median", "p95", "linearize_median",
                            "solve_median", "replayed_default_median"}
        assert row["steps"] == report["mpc_step_ms"][kind]["steps"]
        assert all(_positive_float(row[key]) for key in (
            "median", "p95", "linearize_median", "solve_median"))
        assert row["p95"] >= row["median"]


def test_replay_refreshes_the_jacobians_at_the_interval_asked():
    built = build(generated_team(1))
    mpc = built.mpcs["uav_1"]
    mpc.recorder = StepRecorder(keep_problems=True)
    built.simulate(0.012)
    problems = mpc.recorder.problems
    refreshes = []
    original = mpc.qp.linearize

    def counting(*args, **kwargs):
        refreshes.append(bool(args[5]))
        return original(*args, **kwargs)
    mpc.qp.linearize = counting
    for interval in (1, 10):
        refreshes.clear()
        record = bench.replay(mpc, problems, interval)
        assert len(record.step_times) == len(problems) == 12
        assert sum(refreshes) == (12 if interval == 1 else 2)
    assert mpc.jacobian_interval == 10 and mpc.recorder.problems is problems


@pytest.mark.parametrize("key", ["team", "team_full_rti"])
def test_team_runs_report_their_real_time_factor(report, key):
    team = report[key]
    assert _positive_float(team["wall_s"]) and _positive_float(team["cpu_s"])
    assert team["realtime_factor"] == pytest.approx(
        team["sim_s"] / team["wall_s"], rel=1e-12)
    assert set(team["mpc_step_ms"]) == {"uav_follower", "ugv_1", "ugv_2"}
    assert team["mpc_failures"] == {"uav_follower": 0, "ugv_1": 0,
                                    "ugv_2": 0}


def test_scaling_rows_for_each_generated_team(report):
    rows = report["scaling"]
    assert [row["followers"] for row in rows] == [1, 3, 6, 12]
    for row in rows:
        assert row["sim_s"] == 0.01
        assert row["realtime_factor"] == pytest.approx(
            row["sim_s"] / row["wall_s"], rel=1e-12)
        assert row["wall_per_follower_s"] == pytest.approx(
            row["wall_s"] / row["followers"] / row["sim_s"], rel=1e-12)
        assert row["quadrotors"] + row["unicycles"] == row["followers"]
        assert row["mpc_failures"] == 0
    spread = report["scaling_spread"]
    assert set(spread) == {"wall_per_follower_s", "cpu_per_follower_s"}
    assert all(value >= 0 for value in spread.values())
    assert bench.scaling_spread(rows[:2]) is None


def test_repeated_runs_count_the_fastest_of_the_same_run():
    # A 3-follower team, three 10-ms runs of one built diagram.
    row, run = bench.timed_run(generated_team(3), 0.01, repeats=3)
    assert len(row["wall_s_runs"]) == 3
    assert row["wall_s"] == min(row["wall_s_runs"])
    assert row["wall_s"] == pytest.approx(run.wall_time, rel=0, abs=0)
    # Each run starts from the initial state: the kept run is the same
    # run as a single one.
    single, once = bench.timed_run(generated_team(3), 0.01)
    assert "wall_s_runs" not in single
    assert once.summary()["edges"] == run.summary()["edges"]
    for bad in (0, -1, 1.5, "3"):
        with pytest.raises(ValueError, match="repeats"):
            bench.timed_run(generated_team(3), 0.01, repeats=bad)


def test_quick_scaling_repeats_each_team(monkeypatch):
    seen = []
    real = bench.timed_run

    def counting(scenario, duration, repeats=1):
        seen.append(repeats)
        return real(scenario, duration, repeats)
    monkeypatch.setattr(bench, "timed_run", counting)
    rows = bench.bench_scaling(0.01, (1, 3), bench.SCALING_REPEATS)
    assert seen == [bench.SCALING_REPEATS] * 2
    assert all(len(r["wall_s_runs"]) == bench.SCALING_REPEATS for r in rows)


def test_solver_backends_and_a_skipped_one(report, monkeypatch):
    for name in ("riccati", "clarabel"):
        row = report["solvers"][name]
        assert 0 < row["median"] <= row["p95"]
        assert row["steps"] == row["solved"] == 3
    monkeypatch.setattr(bench, "_solver_unavailable",
                        lambda name: "no licence here")
    assert bench.bench_solvers([], 3, 1, 1.0, ("snopt",)) == {
        "snopt": {"skipped": "no licence here"}}


def test_flops_of_the_full_rti(report):
    # The estimate: about 0.8 MFLOP for the Riccati factorisation
    # of nx = 12, nu = 4, N = 80, the sensitivities about the same
    # (`ocp.flop_counts`): the factor dense by BLAS, its congruence 0.86 of
    # its 1.02; the sensitivities over A's 66 structural nonzeros, 0.72.
    quadrotor = report["flops"]["quadrotor"]
    assert 0.8 < quadrotor["factor_mflop"] < 1.1
    assert 0.6 < quadrotor["sensitivities_mflop"] < 0.8
    assert quadrotor["solve_mflop"] < quadrotor["factor_mflop"]
    for kind, (nx, nu) in (("quadrotor", (12, 4)), ("unicycle", (4, 2))):
        row = report["flops"][kind]
        assert (row["nx"], row["nu"], row["horizon"]) == (nx, nu, 80)
        assert row["mflop_per_step"] >= row["sensitivities_mflop"] + \
            row["factor_mflop"] + row["solve_mflop"]
        assert row["achieved_gflops"] == pytest.approx(
            row["mflop_per_step"] / report["full_rti"][kind]["median"])
    assert report["flops"]["unicycle"]["mflop_per_step"] < \
        quadrotor["mflop_per_step"]


def test_table_shows_every_section(report):
    table = bench.format_table(report)
    for text in ("speed-up", "full real-time iteration", "GFLOP/s",
                 "team, Jacobians every step", "scaling", "spread",
                 "clarabel median", "bench parts"):
        assert text in table


def test_cli_writes_the_report(tmp_path, monkeypatch, capsys):
    asked = {}

    def tiny(**options):
        asked.update(options)
        return _tiny_report(scaling_followers=(1,), backends=("riccati",))
    monkeypatch.setattr(bench, "run_bench", tiny)
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--scaling-duration", "0.5",
                 "--solver-steps", "7", "--json", str(path)]) == 0
    assert asked == {"steps": 1000, "duration": 50.0, "quick": True,
                     "scaling_duration": 0.5, "solver_steps": 7}
    written = json.loads(path.read_text())
    assert written["scaling"][0]["followers"] == 1
    assert written["scaling_spread"] is None
    assert "follower MPC step" in capsys.readouterr().out


def test_naive_baseline_solves_the_same_problem():
    from bearing_formation.diagrams.library import get_scenario
    built = build(get_scenario("uav-ugv"))
    mpc = built.mpcs["ugv_1"]
    mpc.recorder = StepRecorder(keep_problems=True)
    built.simulate(0.005)
    assert len(mpc.recorder.problems) == 5
    assert bench.naive_step(mpc, mpc.recorder.problems[-1])


@pytest.mark.parametrize("followers", [1, 2, 3, 6, 12, 24])
def test_generated_teams_start_apart(followers):
    scenario = generated_team(followers)
    assert len(scenario.followers()) == followers
    assert start_gaps(scenario) >= MIN_GAP
    kinds = [a.kind for a in scenario.followers()]
    assert kinds == follower_kinds(followers)
    if followers % 3 == 0:  # the default team's mix
        assert kinds.count("unicycle") == 2 * kinds.count("quadrotor")


def _runs_without_collisions(followers, duration):
    run = build(generated_team(followers)).simulate(duration)
    summary = run.summary()
    assert summary["collisions"] == []
    assert summary["min_clearance_m"] > 0.1
    assert all(stats["failures"] == 0 for stats in run.mpc_stats.values())
    return summary


def test_generated_team_runs_without_collisions():
    _runs_without_collisions(12, 0.2)


@pytest.mark.slow
def test_generated_team_holds_its_bearings_without_collisions():
    summary = _runs_without_collisions(12, 20.0)
    for edge in summary["edges"]:
        assert edge["bearing_error"]["final"] < 0.05, edge["from"]


@pytest.mark.parametrize("value", [0, -3, 2.0, True, "6"])
def test_generated_team_rejects_a_bad_count(value):
    with pytest.raises(ValueError, match="followers"):
        generated_team(value)
