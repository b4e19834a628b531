"""`formation sweep`: sweep files, Dask runs (a LocalCluster and an
external scheduler), durable rows, resume, rejected points, reports."""

import dataclasses
import io
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.metrics import summarize
from bearing_formation.diagrams.scenario_io import (
    dump_scenario,
    scenario_to_dict,
)
from bearing_formation.diagrams.sweep import Progress
from bearing_formation.diagrams.yaml_files import NumberLoader
from bearing_formation.diagrams.sweep_file import (
    EXAMPLE,
    load_sweep,
    parse_sweep,
    plan_runs,
    run_id,
)
from bearing_formation.diagrams.sweep_worker import flatten_summary

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples" / "sweeps"
DURATION = 0.2
K = "agents[1].controller.weights.K"
# 3 points x 2 seeds: K = -1 is not a valid weight, its 2 runs are rejected.
SWEEP = {
    "name": "test sweep",
    "scenario": "uav-ugv",
    "duration": DURATION,
    "seeds": [1, 2],
    "grid": {K: [500.0, 1000.0, -1.0]},
    "perturb": {"ugv_1": {"uniform_box": [0.05, 0.05, 0.0]}},
}
# Columns that hold times of this machine, not results of the run.
TIMES = ("wall_time_s", "step_time_s", "run_wall_time_s", "finished_at",
         "worker")


def _write(folder, data, name="sweep.yaml"):
    path = folder / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path)


def _rows(folder):
    return pq.read_table(folder / "runs.parquet").to_pylist()


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The sweep of SWEEP, run once by the command on 2 local workers."""
    folder = tmp_path_factory.mktemp("sweep")
    path = _write(folder, SWEEP)
    out = folder / "out"
    assert main(["sweep", path, "--out", str(out), "--workers", "2",
                 "--quiet"]) == 0
    return path, out


def test_local_cluster_sweep_writes_a_row_and_a_summary_per_run(local_sweep):
    path, out = local_sweep
    rows = _rows(out)
    assert len(rows) == 6
    assert [r["status"] for r in rows] == ["ok"] * 4 + ["rejected"] * 2
    assert [r[f"param.{K}"] for r in rows] == [500.0] * 2 + [1000.0] * 2 + \
        [-1.0] * 2
    assert [r["seed"] for r in rows] == [1, 2] * 3
    assert len({r["run_id"] for r in rows}) == 6
    for row in rows[:4]:
        summary = json.loads((out / "runs" / row["run_id"] /
                              "summary.json").read_text())
        assert summary["duration_s"] == DURATION
        assert summary["seed"] == row["seed"]
        flat = flatten_summary(summary)
        assert row["edges[ugv_1->uav_leader].bearing_error.final"] == \
            flat["edges[ugv_1->uav_leader].bearing_error.final"]
        assert row["mpc.ugv_1.failures"] == 0
        assert row["package_version"] == "0.1.0" and row["error"] is None
        assert abs(row["perturb.ugv_1[0]"]) <= 0.05
        assert row["perturb.ugv_1[2]"] == 0.0
    # The same seed perturbs every point's start the same way.
    assert rows[0]["perturb.ugv_1[0]"] == rows[2]["perturb.ugv_1[0]"]
    assert rows[0]["perturb.ugv_1[0]"] != rows[1]["perturb.ugv_1[0]"]


def test_bad_parameter_value_is_a_rejected_row_and_the_others_run(
        local_sweep):
    _, out = local_sweep
    rejected = [r for r in _rows(out) if r["status"] == "rejected"]
    assert len(rejected) == 2
    for row in rejected:
        assert row["error"].startswith("agents[1].controller")
        assert "weights.K" in row["error"] and "-1.0" in row["error"]
        assert row["edges[ugv_1->uav_leader].bearing_error.final"] is None
        assert not (out / "runs" / row["run_id"] / "summary.json").exists()
    stats = json.loads((out / "sweep.json").read_text())
    assert [p["success_rate"] for p in stats["points"]] == [1.0, 1.0, 0.0]
    assert stats["points"][2]["rejected"] == 2
    assert "weights.K" in stats["points"][2]["errors"][0]


def test_sweep_json_and_report_hold_statistics_and_figures(local_sweep):
    _, out = local_sweep
    rows = [r for r in _rows(out) if r["status"] == "ok"]
    stats = json.loads((out / "sweep.json").read_text())
    assert stats["parameters"] == [K] and stats["all"]["ok"] == 4
    final = "edges[ugv_1->uav_leader].bearing_error.final"
    point = stats["points"][0]["figures"][final]
    values = [r[final] for r in rows[:2]]
    np.testing.assert_allclose(point["mean"], np.mean(values), rtol=1e-12)
    np.testing.assert_allclose(point["std"], np.std(values, ddof=1),
                               rtol=1e-12)
    assert point["worst"] == max(values)
    separation = stats["all"]["figures"]["min_separation_m"]
    assert separation["worst"] == min(r["min_separation_m"] for r in rows)
    report = (out / "sweep.md").read_text()
    assert report.startswith("# Sweep test sweep")
    assert "| 500 | 2 | 1 |" in report and "K must be finite" in report
    images = [line[line.index("(") + 1:-1] for line in report.splitlines()
              if line.startswith("![")]
    # The final-error distribution, then one figure per varied parameter
    # (K and the size of ugv_1's perturbation).
    assert images == ["final_bearing_error.png",
                      "against_agents_1_controller_weights_K.png",
                      "against_perturb_ugv_1.png"]
    for image in images:
        assert (out / image).stat().st_size > 5000


def _serial_scenario(row):
    """The run of a row, built in the test process from the library
    scenario without the sweep's code."""
    scenario = get_scenario("uav-ugv")
    follower = scenario.agents[1]
    offset = [row[f"perturb.ugv_1[{k}]"] for k in range(3)]
    follower = dataclasses.replace(
        follower, position=tuple(np.add(follower.position, offset)),
        controller=dataclasses.replace(
            follower.controller, weights={"K": row[f"param.{K}"]}))
    return scenario.replace(agents=[scenario.agents[0], follower],
                            duration=DURATION)


def _results(columns):
    return {key: value for key, value in columns.items()
            if not any(t in key for t in TIMES)}


def test_rows_equal_serial_runs_and_formation_run(local_sweep, tmp_path):
    _, out = local_sweep
    rows = [r for r in _rows(out) if r["status"] == "ok"]
    for row in rows[:3]:
        scenario = _serial_scenario(row)
        # The id is a hash of the resolved scenario and the seed.
        assert row["run_id"] == run_id(scenario_to_dict(scenario),
                                       row["seed"])
        summary = summarize(build(scenario).simulate(DURATION,
                                                     seed=row["seed"]))
        expected = _results(flatten_summary(summary))
        got = {key: row[key] for key in expected}
        assert got.keys() == expected.keys()
        for key, value in expected.items():
            if isinstance(value, float):
                np.testing.assert_allclose(got[key], value, rtol=1e-12,
                                           atol=0, err_msg=key)
            else:
                assert got[key] == value, key
    # ... and `formation run` of the same scenario file and seed.
    row = rows[3]
    path = tmp_path / "scenario.yaml"
    path.write_text(dump_scenario(_serial_scenario(row)))
    assert main(["run", str(path), "--seed", str(row["seed"]),
                 "--out", str(tmp_path / "run"), "--no-plots",
                 "--quiet"]) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    expected = _results(flatten_summary(summary))
    for key, value in expected.items():
        assert row[key] == value, key


def test_rerun_skips_done_runs_and_retries_failed_and_missing(local_sweep,
                                                              tmp_path,
                                                              capsys):
    path, first = local_sweep
    out = tmp_path / "out"
    shutil.copytree(first, out)
    rows = _rows(out)
    runs = out / "runs"
    # An interrupted sweep: one run never finished, one failed.
    missing, failed = rows[0]["run_id"], rows[3]["run_id"]
    shutil.rmtree(runs / missing)
    row = json.loads((runs / failed / "row.json").read_text())
    row.update(status="failed", error="RuntimeError: killed")
    (runs / failed / "row.json").write_text(json.dumps(row))
    (out / "runs.parquet").unlink()
    kept = {r["run_id"]: (runs / r["run_id"] / "row.json").read_bytes()
            for r in rows[1:3]}
    assert main(["sweep", path, "--out", str(out), "--workers", "1"]) == 0
    captured = capsys.readouterr()
    assert "6 runs (2 done before), 4 ok, 0 failed, 2 rejected" in \
        captured.out
    assert "6/6 runs, 0 failed, 2 rejected" in captured.err
    after = _rows(out)
    assert [r["run_id"] for r in after] == [r["run_id"] for r in rows]
    assert [r["status"] for r in after] == ["ok"] * 4 + ["rejected"] * 2
    for run, text in kept.items():  # done runs were not run again
        assert (runs / run / "row.json").read_bytes() == text
    final = "edges[ugv_1->uav_leader].bearing_error.final"
    assert after[0][final] == rows[0][final]
    assert after[3][final] == rows[3][final]


@pytest.fixture
def scheduler_address(tmp_path):
    """A Dask scheduler and one worker started on the loopback interface,
    stopped (by their process ids) after the test."""
    info = tmp_path / "scheduler.json"
    processes = [subprocess.Popen(
        [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
         "--port", "0", "--no-dashboard", "--scheduler-file", str(info)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert info.exists(), "the scheduler did not start within 60 s"
        processes.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", "--scheduler-file",
             str(info), "--host", "127.0.0.1", "--nworkers", "1",
             "--nthreads", "1", "--no-dashboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield json.loads(info.read_text())["address"]
    finally:
        for process in reversed(processes):
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10)


def test_sweep_on_an_external_scheduler(scheduler_address, tmp_path):
    assert scheduler_address.startswith("tcp://127.0.0.1:")
    data = dict(SWEEP, grid={K: [1000.0]}, seeds=[3, 4])
    out = tmp_path / "out"
    assert main(["sweep", _write(tmp_path, data), "--out", str(out),
                 "--scheduler", scheduler_address, "--quiet"]) == 0
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert all(r["worker"].split(":")[1] != str(os.getpid()) for r in rows)


def test_scheduler_address_without_a_protocol_is_a_usage_error(tmp_path, capsys):
    data = dict(SWEEP, grid={K: [1000.0]}, seeds=[1])
    assert main(["sweep", _write(tmp_path, data), "--out",
                 str(tmp_path / "out"), "--scheduler", "127.0.0.1:1"]) == 2
    assert "tcp://HOST:8786" in capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    ({"colour": "red"}, "colour: unknown key"),
    ({"scenario": "no-such"}, "scenario: unknown scenario 'no-such'"),
    ({"duration": -1}, "duration: must be positive, got -1"),
    ({"seeds": [1, 1]}, "seeds: repeats a seed"),
    ({"seeds": {"count": 0}}, "seeds.count: must be a positive integer"),
    ({"seeds": [1, "two"]}, "seeds[1]: must be a non-negative integer"),
    ({"grid": {"agents[1].controller.wieghts.K": [1.0]}},
     "grid.agents[1].controller.wieghts.K: agents[1].controller has no key "
     "'wieghts'"),
    ({"grid": {"agents[1].controller.weights.Q": [1.0]}},
     "grid.agents[1].controller.weights.Q: agents[1].controller: unicycle "
     "follower weights: unknown weight 'Q'"),
    ({"grid": {"agents[7].position": [[0, 0, 0]]}},
     "grid.agents[7].position: index 7 out of range"),
    ({"grid": {"agents[ugv_9].position": [[0, 0, 0]]}},
     "grid.agents[ugv_9].position: no item named 'ugv_9'"),
    ({"grid": {"reference.speedy": [0.1]}},
     "grid.reference.speedy: reference.speedy: unknown key"),
    ({"grid": {"reference.speed": []}},
     "grid.reference.speed: must be a non-empty list of values"),
    ({"random": {"count": 2, "parameters": {
        "reference.speed": {"uniform": [0.08, 0.04]}}}},
     "random.parameters.reference.speed.uniform: needs low < high"),
    ({"random": {"count": 2, "parameters": {
        "reference.speed": {"gaussian": [0.0, 1.0]}}}},
     "random.parameters.reference.speed: must be one of {uniform"),
    ({"perturb": {"ugv_9": {"uniform_box": [0.1, 0.1, 0.0]}}},
     "perturb.ugv_9: unknown agent 'ugv_9'"),
    ({"perturb": {"ugv_1": {"uniform_box": [0.1, 0.1, 0.1]}}},
     "perturb.ugv_1.uniform_box[2]: a unicycle lives at z = 0"),
    ({"perturb": {"ugv_1": {"uniform_box": [0.1, "x", 0.0]}}},
     "perturb.ugv_1.uniform_box[1]: must be a finite number, got 'x'"),
])
def test_bad_sweep_file_is_one_line_naming_the_key_path(tmp_path, capsys,
                                                        change, message):
    path = _write(tmp_path, {**SWEEP, **change})
    assert main(["sweep", path, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert err.startswith(f"formation: error: {path}: ")
    assert not (tmp_path / "out" / "runs.parquet").exists()


def test_sweep_needs_a_file_and_an_output_folder(capsys):
    assert main(["sweep", "--out", "x"]) == 2
    assert "needs a SWEEP.yaml" in capsys.readouterr().err


def test_example_and_example_files_plan_their_runs(capsys):
    assert main(["sweep", "--example"]) == 0
    text = capsys.readouterr().out
    assert text == EXAMPLE
    sweep = parse_sweep(yaml.load(text, Loader=NumberLoader))
    tasks = plan_runs(sweep)
    assert len(sweep.points) == 4 and len(tasks) == 12
    assert all(task.error is None for task in tasks)
    for path in sorted(EXAMPLES.glob("*.yaml")):
        tasks = plan_runs(load_sweep(str(path)))
        assert tasks and all(task.error is None for task in tasks), path


def test_plan_is_deterministic_and_samples_come_from_the_sweep_seed():
    data = {"scenario": "uav-ugv", "seeds": {"count": 3, "start": 5},
            "grid": {K: [500.0, 1000.0]},
            "random": {"count": 4, "seed": 11, "parameters": {
                "reference.speed": {"uniform": [0.04, 0.08]},
                "noise.bearing": {"log_uniform": [1e-4, 1e-2]},
                "agents[ugv_1].controller.distance": {
                    "choice": ["true", "estimated"]}}}}
    first, again = plan_runs(parse_sweep(data)), plan_runs(parse_sweep(data))
    assert [t.run_id for t in first] == [t.run_id for t in again]
    assert len(first) == 2 * 4 * 3 and {t.seed for t in first} == {5, 6, 7}
    speeds = [t.params["reference.speed"] for t in first]
    assert all(0.04 <= s <= 0.08 for s in speeds)
    assert all(1e-4 <= t.params["noise.bearing"] <= 1e-2 for t in first)
    # The resolved scenario carries the sampled values (by agent name).
    task = first[0]
    assert task.scenario["reference"]["speed"] == speeds[0]
    assert task.scenario["agents"][1]["controller"]["distance"] == \
        task.params["agents[ugv_1].controller.distance"]
    other = plan_runs(parse_sweep({**data, "random": {
        **data["random"], "seed": 12}}))
    assert [t.params["reference.speed"] for t in other] != speeds


def test_progress_bar_counts_runs_and_estimates_the_time_left():
    stream = io.StringIO()
    bar = Progress(total=4, done=1, stream=stream)
    bar.update("rejected")
    assert "2/4 runs, 0 failed, 1 rejected" in bar.text()
    assert "after the first run" in bar.text()
    bar.update("failed")
    assert "3/4 runs, 1 failed, 1 rejected, ~" in bar.text()
    bar.update("ok")
    assert "4/4 runs, 1 failed, 1 rejected, done in" in stream.getvalue()
    quiet = io.StringIO()
    Progress(total=1, done=0, stream=quiet, enabled=False).update("ok")
    assert quiet.getvalue() == ""


def test_a_worker_killed_mid_run_has_its_task_retried(tmp_path):
    from bearing_formation.diagrams.sweep import connect, run_sweep
    import signal
    import threading
    sweep = parse_sweep(dict(SWEEP, duration=0.3, grid={K: [1000.0]},
                             seeds=[1, 2]))
    client, cluster = connect(workers=2)
    try:
        pids = client.run(os.getpid)
        outcome = {}
        thread = threading.Thread(target=lambda: outcome.update(
            done=run_sweep(sweep, str(tmp_path), client=client,
                           progress=False)))
        thread.start()
        deadline = time.monotonic() + 120
        busy = {}
        while not busy and time.monotonic() < deadline:
            busy = {w: keys for w, keys in client.processing().items()
                    if keys}
            time.sleep(0.05)
        assert busy, "no task started within 120 s"
        victim = next(iter(busy))
        os.kill(pids[victim], signal.SIGKILL)  # a worker this test started
        thread.join(timeout=300)
        assert not thread.is_alive()
    finally:
        client.close()
        cluster.close()
    assert outcome["done"].counts == {"ok": 2, "failed": 0, "rejected": 0}
    rows = _rows(tmp_path)
    assert all(r["worker"].split(":")[1] != str(pids[victim]) for r in rows)


def test_bench_reports_runs_per_minute():
    from bearing_formation.diagrams.sweep_bench import (
        bench_sweep,
        format_bench,
    )
    result = bench_sweep(runs=2, duration=0.05, workers=1)
    assert result["workers"] == 1 and result["runs_per_minute"] > 0
    np.testing.assert_allclose(result["runs_per_minute"],
                               120.0 / result["wall_s"], rtol=1e-12)
    text = format_bench({"runs": 2, "scenario": "uav-ugv", "duration_s": 0.05,
                         "machine": {"cores": 2}, "speedup_2_vs_1": 1.9,
                         "results": [result, dict(result, workers=2)]})
    assert "2 workers / 1 worker: 1.90x" in text


def test_readme_sweep_file_is_the_example_it_describes():
    readme = (EXAMPLES.parents[1] / "README.md").read_text()
    section = readme[readme.index("## Sweeps"):]
    block = section[section.index("```yaml\n") + 8:]
    block = block[:block.index("```")]
    readme_sweep = parse_sweep(yaml.load(block, Loader=NumberLoader))
    example = parse_sweep(yaml.load(EXAMPLE, Loader=NumberLoader))
    assert [t.run_id for t in plan_runs(readme_sweep)] == \
        [t.run_id for t in plan_runs(example)]
