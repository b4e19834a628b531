"""One run of a sweep, executed inside a Dask worker.

A task carries data only (the resolved scenario's dict and a seed): the
worker builds the Drake diagram itself (Drake systems do not pickle), runs
it exactly as `formation run` does, and returns the summary and a row.
"""

import os
import socket
import time
import traceback
import warnings

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_REJECTED = "rejected"


def package_version():
    from importlib import metadata
    try:
        return metadata.version("bearing-formation")
    except metadata.PackageNotFoundError:
        from bearing_formation import __version__
        return __version__


def flatten_summary(summary):
    """summary.json -> {column: scalar}: nested keys joined by '.', edges
    keyed by `from->to`, lists of numbers by index
    (``agents.ugv_1.final_position[0]``)."""
    columns = {}

    def visit(prefix, value):
        if isinstance(value, dict):
            for key, item in value.items():
                visit(f"{prefix}.{key}" if prefix else key, item)
        elif isinstance(value, list):
            for k, item in enumerate(value):
                visit(f"{prefix}[{k}]", item)
        else:
            columns[prefix] = value

    for key, value in summary.items():
        if key == "edges":
            for edge in value:
                name = f"edges[{edge['from']}->{edge['to']}]"
                for field, item in edge.items():
                    if field not in ("from", "to"):
                        visit(f"{name}.{field}", item)
        else:
            visit(key, value)
    return columns


def run_task(task):
    """Runs one `RunTask` (given as a dict: run_id, scenario, seed); returns
    {"status", "error", "summary", "wall_time_s", "worker", "warnings"}.
    Any exception of the build or the run is a `failed` result, not a lost
    task; warnings go into the result, not to the worker's stderr."""
    start = time.perf_counter()
    result = {"status": STATUS_OK, "error": None, "summary": None,
              "worker": f"{socket.gethostname()}:{os.getpid()}",
              "package_version": package_version()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _run(task, result)
    result["warnings"] = sorted({str(w.message) for w in caught}) or None
    result["wall_time_s"] = time.perf_counter() - start
    return result


def _run(task, result):
    try:
        from bearing_formation.diagrams.build import build
        from bearing_formation.diagrams.metrics import summarize
        from bearing_formation.diagrams.scenario_io import scenario_from_dict
        scenario = scenario_from_dict(task["scenario"])
        run = build(scenario).simulate(scenario.duration, seed=task["seed"])
        result["summary"] = summarize(run)
    except Exception as error:  # noqa: BLE001 -- reported in the row
        result["status"] = STATUS_FAILED
        result["error"] = f"{type(error).__name__}: {error}"
        result["traceback"] = traceback.format_exc(limit=8)
