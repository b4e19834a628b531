"""The results of a sweep on disk, durable run by run.

    DIR/sweep.yaml            the sweep file as run
    DIR/runs/ID/row.json      one run's row (written first, atomically)
    DIR/runs/ID/summary.json  its summary.json (runs that finished)
    DIR/runs.parquet          every row of the sweep, one table

A row is durable once its `row.json` is renamed into place (written to a
temporary file, flushed and fsync'd first): a Ctrl-C, a killed worker or a
killed client loses no finished run. `runs.parquet` is rebuilt from the
rows as they arrive (at most once a second, and at the end) by the same
atomic rename, so a reader never sees half a file; rerunning the sweep
rebuilds it from every row on disk.
"""

import datetime
import json
import os
import time

from bearing_formation.diagrams.sweep_worker import (
    STATUS_REJECTED,
    flatten_summary,
    package_version,
)

PARAM_PREFIX = "param."
PERTURB_PREFIX = "perturb."
# Columns every row has, first in the table.
LEADING = ("run_id", "point", "seed", "status", "error")
TRAILING = ("warnings", "run_wall_time_s", "worker", "package_version",
            "finished_at")


def write_atomically(path, text):
    """Writes `text` to `path` so that the file is either old or whole."""
    temporary = f"{path}.tmp{os.getpid()}"
    with open(temporary, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def make_row(task, result):
    """The table row of a task and its result (`sweep_worker.run_task`'s,
    or None for a rejected point)."""
    row = {"run_id": task.run_id, "point": task.point, "seed": task.seed}
    if result is None:
        row.update(status=STATUS_REJECTED, error=task.error)
    else:
        row.update(status=result["status"], error=result["error"])
    row.update({f"{PARAM_PREFIX}{path}": value
                for path, value in task.params.items()})
    for name, offset in task.perturbation.items():
        row.update({f"{PERTURB_PREFIX}{name}[{k}]": v
                    for k, v in enumerate(offset)})
    result = result or {}
    row["warnings"] = "; ".join(result.get("warnings") or []) or None
    row["run_wall_time_s"] = result.get("wall_time_s")
    row["worker"] = result.get("worker")
    row["package_version"] = result.get("package_version",
                                        package_version())
    row["finished_at"] = datetime.datetime.now(
        datetime.timezone.utc).isoformat(timespec="seconds")
    if result.get("summary"):
        row.update(flatten_summary(result["summary"]))
    return row


def _column(values):
    import pyarrow as pa
    if all(value is None for value in values):
        return pa.array(values, type=pa.float64())
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError):
        # Mixed types (a grid of numbers and names): JSON text.
        return pa.array([None if v is None else json.dumps(v)
                         for v in values], type=pa.string())


def rows_to_table(rows):
    """A pyarrow Table of rows with different keys (missing -> null)."""
    import pyarrow as pa
    names = list(LEADING)
    for row in rows:
        names += [key for key in row if key not in names]
    order = [n for n in names if n not in TRAILING] + list(TRAILING)
    return pa.table({name: _column([row.get(name) for row in rows])
                     for name in order})


class ResultStore:
    """The rows of one sweep in DIR, by run id."""

    def __init__(self, folder, min_interval=1.0):
        self.folder = folder
        self.runs = os.path.join(folder, "runs")
        os.makedirs(self.runs, exist_ok=True)
        self.min_interval = min_interval
        self._written = 0.0
        self._dirty = False
        self.rows = {}
        self.order = None  # run ids in plan order, for the table

    def load(self, run_ids):
        """Reads the rows on disk of these runs; returns them by id."""
        for run_id in run_ids:
            path = os.path.join(self.runs, run_id, "row.json")
            try:
                with open(path) as f:
                    self.rows[run_id] = json.load(f)
            except (OSError, ValueError):
                continue  # never finished, or not this sweep's
        return dict(self.rows)

    def record(self, row, summary=None):
        """Makes one row durable, then refreshes runs.parquet if due."""
        folder = os.path.join(self.runs, row["run_id"])
        os.makedirs(folder, exist_ok=True)
        if summary is not None:
            write_atomically(os.path.join(folder, "summary.json"),
                             json.dumps(summary, indent=2))
        write_atomically(os.path.join(folder, "row.json"), json.dumps(row))
        self.rows[row["run_id"]] = row
        self._dirty = True
        if time.monotonic() - self._written >= self.min_interval:
            self.write_table()

    def write_table(self):
        """runs.parquet from the rows held (of `order` when it is set)."""
        import pyarrow.parquet as pq
        ids = [i for i in (self.order or self.rows) if i in self.rows]
        path = os.path.join(self.folder, "runs.parquet")
        temporary = f"{path}.tmp{os.getpid()}"
        pq.write_table(rows_to_table([self.rows[i] for i in ids]),
                       temporary)
        with open(temporary, "rb") as f:
            os.fsync(f.fileno())
        os.replace(temporary, path)
        self._written = time.monotonic()
        self._dirty = False
        return path
