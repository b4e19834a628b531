"""`formation sweep --bench`: sweep throughput in runs per minute with 1
and 2 local workers.

The same sweep (seeds of one scenario, the follower's start perturbed) runs
on a LocalCluster of 1 and then 2 worker processes. Each cluster is started
and its workers warmed up (imports, compiled kernels loaded from Numba's
cache, one tiny run) before the clock starts; the time counted runs from
the first task sent to the last result recorded, so rows are written but
the report is not.
"""

import tempfile
from importlib import metadata

from bearing_formation.diagrams.sweep import connect, run_sweep
from bearing_formation.diagrams.sweep_file import parse_sweep

BENCH_SCENARIO = "uav-ugv"


def _warm_up():
    """Runs 10 ms of the bench scenario in this worker."""
    from bearing_formation.diagrams.library import get_scenario
    from bearing_formation.diagrams.scenario_io import scenario_to_dict
    from bearing_formation.diagrams.sweep_worker import run_task
    scenario = scenario_to_dict(get_scenario(BENCH_SCENARIO))
    scenario["duration"] = 0.01
    return run_task({"scenario": scenario, "seed": 0})["status"]


def bench_sweep(runs, duration, workers):
    """Runs per minute of a sweep of `runs` runs on `workers` workers."""
    sweep = parse_sweep({
        "name": "bench", "scenario": BENCH_SCENARIO, "duration": duration,
        "seeds": {"count": runs, "start": 1},
        "perturb": {"ugv_1": {"uniform_box": [0.05, 0.05, 0.0]}}})
    client, cluster = connect(workers)
    try:
        client.run(_warm_up)
        with tempfile.TemporaryDirectory() as folder:
            outcome = run_sweep(sweep, folder, client=client,
                                progress=False)
    finally:
        client.close()
        cluster.close()
    if outcome.counts["ok"] != runs:
        raise RuntimeError(f"bench sweep: {outcome.counts}")
    return {"workers": workers, "wall_s": outcome.run_time_s,
            "runs_per_minute": 60.0 * runs / outcome.run_time_s}


def run_sweep_bench(runs=24, duration=4.0):
    """The bench report: throughput with 1 and 2 workers, the ratio."""
    from bearing_formation.diagrams.bench import machine
    results = [bench_sweep(runs, duration, n) for n in (1, 2)]
    info = machine()
    for package in ("dask", "distributed", "pyarrow"):
        info["versions"][package] = metadata.version(package)
    return {"scenario": BENCH_SCENARIO, "runs": runs, "duration_s": duration,
            "results": results,
            "speedup_2_vs_1": results[1]["runs_per_minute"]
            / results[0]["runs_per_minute"], "machine": info}


def format_bench(report):
    lines = [f"sweep throughput: {report['runs']} runs of "
             f"{report['scenario']}, {report['duration_s']:g} s each "
             f"({report['machine']['cores']} cores)",
             "workers  wall [s]  runs/min"]
    for result in report["results"]:
        lines.append(f"{result['workers']:7d}  {result['wall_s']:8.1f}  "
                     f"{result['runs_per_minute']:8.1f}")
    lines.append(f"2 workers / 1 worker: {report['speedup_2_vs_1']:.2f}x")
    return "\n".join(lines)
