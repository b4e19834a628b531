import json
import shutil

import numpy as np
import pytest

from bearing_formation.diagrams.cli import main


def test_list_prints_one_line_per_scenario(capsys):
    assert main(["list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [line.split()[0] for line in lines]
    assert "team" in names and "ugv-tracking" in names
    assert len(names) == len(set(names)) == 14


def test_run_writes_summary_and_plots(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "ugv-distance-lf", "--duration", "2", "--out",
                 str(out), "--seed", "3", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "ugv-distance-lf"
    assert summary["duration_s"] == 2.0 and summary["seed"] == 3
    for key in ("agents", "edges", "mpc", "min_separation_m", "wall_time_s"):
        assert key in summary
    agent = summary["agents"]["ugv_follower"]
    assert agent["kind"] == "unicycle" and agent["role"] == "follower"
    assert agent["actuator_limit"] == 20.0
    assert len(agent["final_position"]) == 3
    for figure in ("trajectories", "errors", "velocities", "actuators"):
        assert (out / f"{figure}.png").stat().st_size > 10000
    report = (out / "report.md").read_text()
    assert report.startswith("# ugv-distance-lf")
    assert "| ugv_follower -> ugv_leader |" in report
    assert "![trajectories.png](trajectories.png)" in report


def test_run_without_plots_and_of_a_formation_scenario(tmp_path):
    assert main(["run", "bearing-leaderless", "--duration", "1", "--out",
                 str(tmp_path), "--no-plots", "--quiet"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "centroid_drift_m" in summary["formation"]
    assert not (tmp_path / "trajectories.png").exists()


@pytest.mark.parametrize("argv, message", [
    (["run", "no-such-scenario", "--out", "{tmp}"], "unknown scenario"),
    (["run", "ugv-tracking", "--duration", "0", "--out", "{tmp}"],
     "must be positive"),
    (["run", "ugv-tracking", "--duration", "-3", "--out", "{tmp}"],
     "must be positive"),
    (["run", "ugv-tracking", "--out", "/proc/forbidden/out"],
     "cannot create output folder"),
    (["graph", "team", "--out", "{tmp}/graph.png"], ".svg or .dot"),
    (["run", "uav-uav", "--horizon", "0", "--out", "{tmp}"],
     "must be positive"),
    (["run", "uav-uav", "--mpc-solver", "cplex", "--out", "{tmp}"],
     "solver"),
    (["run", "ugv-tracking", "--distance", "nominal", "--out", "{tmp}"],
     "ugv-tracking has no MPC follower: distance would not act"),
    (["run", "bearing-leaderless", "--horizon", "10", "--out", "{tmp}"],
     "bearing-leaderless has no MPC follower: horizon would not act"),
])
def test_bad_arguments_give_one_line_and_exit_code_2(argv, message, tmp_path,
                                                      capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as exit_info:
        code = main(argv)
        raise SystemExit(code)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]
    assert "Traceback" not in "\n".join(err)


def test_graph_writes_dot_and_svg(tmp_path):
    dot = tmp_path / "team.dot"
    assert main(["graph", "team", "--out", str(dot), "--quiet"]) == 0
    text = dot.read_text()
    assert "uav_leader" in text and "ugv_1_mpc" not in text  # depth 1
    assert main(["graph", "team", "--out", str(dot), "--depth", "2",
                 "--quiet"]) == 0
    text = dot.read_text()
    for name in ("uav_leader", "ugv_1_mpc", "uav_follower_bearing_sensor"):
        assert name in text
    if shutil.which("dot") is None:
        pytest.skip("Graphviz dot is not installed")
    svg = tmp_path / "team.svg"
    assert main(["graph", "team", "--out", str(svg), "--quiet"]) == 0
    assert svg.read_text().lstrip().startswith(("<?xml", "<svg"))


def test_rigidity_reports_json(tmp_path, capsys):
    path = tmp_path / "f.yaml"
    path.write_text("dimension: 2\n"
                    "positions: [[0, 0], [1, 0], [1, 1], [0, 1]]\n"
                    "edges: [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]\n"
                    "leaders: [0, 1]\n"
                    "leader_positions: [[2, 3], [4, 3]]\n")
    assert main(["rigidity", str(path)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["infinitesimally_rigid"] is True
    assert report["rank"] == report["expected_rank"] == 5
    assert report["unique_target"] is True
    np.testing.assert_allclose(report["follower_positions"], [[4, 5], [2, 5]])
    assert report["lambda_min_Bff"] > 0


def test_rigidity_with_headings(tmp_path, capsys):
    path = tmp_path / "h.yaml"
    path.write_text("dimension: 2\n"
                    "positions: [[0, 0], [1, 0], [1, 1], [0, 1]]\n"
                    "edges: [[0, 1], [1, 2], [2, 3], [3, 0]]\n"
                    "headings: [0.0, 0.3, -0.5, 1.0]\n")
    assert main(["rigidity", str(path)]) == 0
    report = json.loads(capsys.readouterr().out)
    # 4 directed edges give 8 rows; rigidity needs 3 n - 4 = 8 but the
    # 4-cycle leaves a non-trivial motion.
    assert report["with_headings"] is True
    assert report["expected_rank"] == 8
    assert report["rank"] < 8 and not report["infinitesimally_rigid"]


@pytest.mark.parametrize("text, message", [
    ("dimension: 2\nedges: [[0, 1]]\n", "missing key 'positions'"),
    ("dimension: 2\npositions: [[0, 0], [1, 0]]\nedges: [[0, 5]]\n",
     "out of range"),
    ("dimension: 2\npositions: [[0, 0], [1, 0]]\nedges: [[1, 1]]\n",
     "self-loop"),
    ("dimension: 2\npositions: [[0, 0], [0, 0]]\nedges: [[0, 1]]\n",
     "same point"),
    ("dimension: 4\npositions: [[0, 0], [0, 1]]\nedges: [[0, 1]]\n",
     "dimension must be 2 or 3"),
    ("dimension: 2\npositions: [[0, 0], [0, 1]]\nedges: [[0, 1]]\n"
     "leaders: [0]\n", "go together"),
    ("- 1\n- 2\n", "expected a mapping"),
])
def test_rigidity_rejects_bad_files(tmp_path, capsys, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["rigidity", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert main(["rigidity", str(tmp_path / "missing.yaml")]) == 2


def test_progress_bar_shows_time_and_real_time_factor(capsys):
    from bearing_formation.diagrams.cli import _progress_printer
    assert _progress_printer(False) is None
    show = _progress_printer(True)
    show(5.0, 10.0, 2.5)
    show(10.0, 10.0, 5.0)
    err = capsys.readouterr().err
    assert "5.0/10.0 s" in err and "real-time factor  2.00" in err
    assert err.endswith("\n")


def test_run_is_quiet_when_not_on_a_terminal(tmp_path, capsys):
    # pytest's stderr is not a terminal: no progress bar even for > 2 s.
    assert main(["run", "ugv-tracking", "--duration", "3", "--out",
                 str(tmp_path), "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert "real-time factor" not in captured.err
    assert "wrote" in captured.out
