"""`formation sweep`: Monte Carlo and parameter studies on Dask.

`run_sweep(sweep, folder)` plans the runs of a checked sweep file
(`sweep_file`), skips those whose row on disk says `ok`, records rejected
points at once, and sends the rest to a Dask cluster: a `LocalCluster` of
worker processes, or an existing scheduler. Each task is data only; the
worker builds its diagram (`sweep_worker.run_task`). Rows are made durable
as results arrive (`sweep_store`), and at the end `runs.parquet`,
`sweep.json` and `sweep.md` are written (`sweep_report`).

A worker that dies mid-run has its task rescheduled by Dask's scheduler (up
to `distributed.scheduler.allowed-failures` times); past that the run is a
`failed` row, retried by the next invocation like any failed run.
"""

import dataclasses
import os
import sys
import time
import uuid

import yaml

from bearing_formation.diagrams.sweep_file import plan_runs
from bearing_formation.diagrams.sweep_store import (
    ResultStore,
    make_row,
    write_atomically,
)
from bearing_formation.diagrams.sweep_worker import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_REJECTED,
    package_version,
    run_task,
)


class SchedulerError(RuntimeError):
    """The Dask scheduler cannot be reached."""


@dataclasses.dataclass
class SweepOutcome:
    """What a sweep did: counts by status and the files it wrote."""

    runs: int
    skipped: int  # ok rows already on disk
    counts: dict  # status -> runs of this sweep, on disk now
    written: list
    wall_time_s: float
    run_time_s: float = 0.0  # first task sent to last result received


def _duration_text(seconds):
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


class Progress:
    """A one-line progress bar on a stream: runs done, failed, rejected
    and the time left (from this session's rate)."""

    def __init__(self, total, done, stream=None, enabled=True):
        self.total, self.done = total, done
        self.failed = self.rejected = self.finished = 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.start = time.monotonic()
        self._last = 0.0
        self._closed = False
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, status=None):
        if status is not None:
            self.done += 1
            self.failed += status == STATUS_FAILED
            self.rejected += status == STATUS_REJECTED
            self.finished += status != STATUS_REJECTED
        self.show()

    def text(self):
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        remaining = self.total - self.done
        elapsed = time.monotonic() - self.start
        if remaining == 0:
            left = f"done in {_duration_text(elapsed)}"
        elif self.finished:
            left = f"~{_duration_text(elapsed / self.finished * remaining)} "\
                   "left"
        else:
            left = "time left: after the first run"
        return (f"sweep [{'#' * filled}{'.' * (width - filled)}] "
                f"{self.done}/{self.total} runs, {self.failed} failed, "
                f"{self.rejected} rejected, {left}")

    def show(self):
        if not self.enabled or self._closed:
            return
        final = self.done == self.total
        self._closed = final
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.text() + ("\n" if final else ""))
        elif final or now - self._last >= 10.0:
            self.stream.write(self.text() + "\n")
            self._last = now
        self.stream.flush()


def available_cores():
    """The cores this process may run on (its affinity where known)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def connect(workers=None, scheduler=None):
    """A Dask client and the cluster it owns (None for an existing
    scheduler's): a LocalCluster of `workers` processes (default: the
    cores) with one thread each, on the loopback interface."""
    import logging

    from distributed import Client, LocalCluster
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as error:
            raise SchedulerError(f"cannot reach the Dask scheduler at "
                                 f"{scheduler!r}: {error}") from None
    cluster = LocalCluster(n_workers=workers or available_cores(),
                           threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _check_versions(client, stream):
    """Warns when a worker runs another version of the package."""
    mine = package_version()
    try:
        theirs = client.run(package_version)
    except Exception as error:  # noqa: BLE001 -- a warning, not fatal
        stream.write(f"warning: cannot ask the workers for their "
                     f"bearing-formation version ({error})\n")
        return
    other = {w: v for w, v in theirs.items() if v != mine}
    if other:
        stream.write(f"warning: workers run bearing-formation "
                     f"{sorted(set(other.values()))}, this client {mine}\n")


def _failed_result(error):
    return {"status": STATUS_FAILED, "summary": None, "wall_time_s": None,
            "worker": None,
            "error": f"{type(error).__name__}: {error}"}


def _execute(client, tasks, store, progress):
    """Sends the tasks to the cluster and records each result as it
    arrives."""
    from distributed import as_completed
    token = uuid.uuid4().hex[:8]
    futures = {}
    for task in tasks:
        payload = {"run_id": task.run_id, "scenario": task.scenario,
                   "seed": task.seed}
        future = client.submit(run_task, payload, pure=False,
                               key=f"formation-run-{task.run_id}-{token}")
        futures[future] = task
    try:
        for future in as_completed(futures):
            task = futures.pop(future)
            try:
                result = future.result()
            except Exception as error:  # noqa: BLE001 -- KilledWorker, ...
                result = _failed_result(error)
            store.record(make_row(task, result), result.get("summary"))
            progress.update(result["status"])
    finally:
        for future in futures:
            future.cancel()


def run_sweep(sweep, folder, workers=None, scheduler=None, client=None,
              progress=True, stream=None):
    """Runs the sweep into `folder` (resuming what is there); returns a
    `SweepOutcome`. A given `client` is used as it is (and not closed)."""
    stream = stream or sys.stderr
    start = time.monotonic()
    os.makedirs(folder, exist_ok=True)
    write_atomically(os.path.join(folder, "sweep.yaml"),
                     yaml.safe_dump(sweep.source, sort_keys=False))
    tasks = plan_runs(sweep)
    store = ResultStore(folder)
    store.order = [task.run_id for task in tasks]
    previous = store.load(store.order)
    done = {i for i, row in previous.items() if row["status"] == STATUS_OK}
    pending = [task for task in tasks if task.run_id not in done]
    todo = [task for task in pending if task.error is None]
    own = cluster = None
    run_time = 0.0
    if todo and client is None:  # a bad --scheduler fails before any row
        client, cluster = connect(workers, scheduler)
        own = client
    bar = Progress(len(tasks), len(done), stream, progress)
    try:
        for task in pending:
            if task.error is not None:
                store.record(make_row(task, None))
                bar.update(STATUS_REJECTED)
        bar.show()
        if todo:
            _check_versions(client, stream)
            started = time.monotonic()
            _execute(client, todo, store, bar)
            run_time = time.monotonic() - started
    finally:
        store.write_table()
        if own is not None:
            own.close()
            if cluster is not None:
                cluster.close()
    rows = [store.rows[i] for i in store.order if i in store.rows]
    from bearing_formation.diagrams.sweep_report import write_sweep_report
    written = [os.path.join(folder, "runs.parquet")] + \
        write_sweep_report(sweep, rows, folder)
    counts = {status: sum(r["status"] == status for r in rows)
              for status in (STATUS_OK, STATUS_FAILED, STATUS_REJECTED)}
    return SweepOutcome(runs=len(tasks), skipped=len(done), counts=counts,
                        written=written,
                        wall_time_s=time.monotonic() - start,
                        run_time_s=run_time)
