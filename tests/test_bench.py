import json

from bearing_formation.diagrams import bench
from bearing_formation.diagrams.cli import main
from bearing_formation.systems.mpc.follower import StepRecorder


def test_bench_report_has_the_documented_keys(tmp_path, monkeypatch, capsys):
    # A tiny run: the keys and the table, not the speed (measured by hand).
    monkeypatch.setattr(bench, "bench_team", lambda duration: {
        "sim_s": duration, "wall_s": 1.0, "realtime_factor": duration,
        "peak_rss_mb": 1.0, "mpc_failures": {},
        "mpc_step_ms": {"uav_follower": {"median": 0.2, "p95": 0.9,
                                         "max": 3.0}}})
    original = bench.bench_mpc
    monkeypatch.setattr(bench, "bench_mpc",
                        lambda steps, baseline_steps: original(30, 3))
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(path)]) == 0
    report = json.loads(path.read_text())
    for kind in ("quadrotor", "unicycle"):
        row = report["mpc_step_ms"][kind]
        for key in ("median", "p95", "max", "linearize_median",
                    "solve_median", "qp_iterations_median"):
            assert key in row
        assert row["steps"] == 30
        assert row["median"] > 0
        assert report["baseline_step_ms"][kind]["median"] > 0
        assert report["speedup_vs_baseline"][kind] > 0
    assert set(report["team"]) >= {"sim_s", "wall_s", "realtime_factor",
                                   "peak_rss_mb"}
    assert report["machine"]["cores"] >= 1
    out = capsys.readouterr().out
    assert "speed-up" in out and "uav_follower median 0.200" in out


def test_naive_baseline_solves_the_same_problem():
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.library import get_scenario
    built = build(get_scenario("uav-ugv"))
    mpc = built.mpcs["ugv_1"]
    mpc.recorder = StepRecorder(keep_problems=True)
    built.simulate(0.005)
    assert len(mpc.recorder.problems) == 5
    assert bench.naive_step(mpc, mpc.recorder.problems[-1])


def test_team_bench_reports_every_mpc_step_of_the_run():
    team = bench.bench_team(0.01)
    assert team["sim_s"] == 0.01 and team["realtime_factor"] > 0
    assert set(team["mpc_step_ms"]) == {"uav_follower", "ugv_1", "ugv_2"}
    for row in team["mpc_step_ms"].values():
        assert 0 < row["median"] <= row["p95"] <= row["max"]
    assert team["mpc_failures"] == {"uav_follower": 0, "ugv_1": 0,
                                    "ugv_2": 0}
