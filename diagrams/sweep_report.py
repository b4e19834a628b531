"""A sweep's rows -> DIR/sweep.json (statistics per parameter point) and
DIR/sweep.md with its figures.

The main figures of a run are, per bearing edge, the final bearing error,
its largest value over the last 10 s and its settling time, the minimum
separation and each MPC's failures. Per point: mean, standard deviation,
95th percentile and worst value over its `ok` runs, and the success rate
(ok runs / runs). Figures are drawn on `matplotlib.figure.Figure` objects
(no pyplot, no backend selection).
"""

import json
import math
import os
import re

import numpy as np

from bearing_formation.diagrams.plots import save_figure
from bearing_formation.diagrams.report import _fmt
from bearing_formation.diagrams.sweep_store import (
    PARAM_PREFIX,
    PERTURB_PREFIX,
    write_atomically,
)
from bearing_formation.diagrams.sweep_worker import (
    STATUS_FAILED,
    STATUS_OK,
    STATUS_REJECTED,
)

_EDGE = re.compile(r"^edges\[(.+)\]\.bearing_error\.(final|max_last_10s|"
                   r"settling_time_s)$")
_MPC_FAILURES = re.compile(r"^mpc\.[^.]+\.failures$")
# The worst value of a figure: the largest, but the smallest separation.
_LOWER_IS_WORSE = ("min_separation_m",)


def main_figures(rows):
    """The main figure columns present in the rows, in a stable order."""
    names = []
    for row in rows:
        names += [key for key in row if key not in names and (
            _EDGE.match(key) or _MPC_FAILURES.match(key)
            or key in _LOWER_IS_WORSE)]
    return sorted(names, key=lambda n: (not n.startswith("edges"), n))


def final_error_columns(rows):
    return [n for n in main_figures(rows)
            if n.endswith(".bearing_error.final")]


def _statistics(name, values):
    """mean, std, p95, worst of a figure over runs; settling times that
    never came (null) count in `settled_rate` and make `worst` null."""
    present = np.array([v for v in values if v is not None], dtype=float)
    stats = {"runs": len(values)}
    if name.endswith("settling_time_s"):
        stats["settled_rate"] = present.size / len(values) if values else None
    if present.size == 0:
        return {**stats, "mean": None, "std": None, "p95": None,
                "worst": None}
    lower = name in _LOWER_IS_WORSE
    worst = float(present.min() if lower else present.max())
    if name.endswith("settling_time_s") and present.size < len(values):
        worst = None  # some run never settled
    return {**stats, "mean": float(present.mean()),
            "std": float(present.std(ddof=1)) if present.size > 1 else 0.0,
            "p95": float(np.percentile(present, 5 if lower else 95)),
            "worst": worst}


def _group(rows, figures):
    counts = {status: sum(r["status"] == status for r in rows)
              for status in (STATUS_OK, STATUS_FAILED, STATUS_REJECTED)}
    ok = [r for r in rows if r["status"] == STATUS_OK]
    return {"runs": len(rows), **counts,
            "success_rate": counts[STATUS_OK] / len(rows) if rows else None,
            "figures": {name: _statistics(name, [r.get(name) for r in ok])
                        for name in figures} if ok else {}}


def aggregate(sweep, rows):
    """The sweep.json dictionary of a sweep and its rows (plan order)."""
    figures = main_figures(rows)
    points = []
    for k, params in enumerate(sweep.points):
        group = [r for r in rows if r["point"] == k]
        entry = {"point": k, "params": params, **_group(group, figures)}
        errors = {r["error"] for r in group if r["error"]}
        if errors:
            entry["errors"] = sorted(errors)
        points.append(entry)
    return {"sweep": sweep.name, "scenario": sweep.scenario,
            "duration_s": sweep.duration, "seeds": list(sweep.seeds),
            "parameters": sweep.parameters,
            "perturb": {name: list(h) for name, h in sweep.perturb.items()},
            "all": _group(rows, figures), "points": points}


def _varied(sweep, rows):
    """(name, label, values per row) of every varied parameter: the
    point's key paths and, per perturbed agent, the size of its offset."""
    axes = [(path, path, [r.get(PARAM_PREFIX + path) for r in rows])
            for path in sweep.parameters]
    for name in sweep.perturb:
        norms = []
        for row in rows:
            offset = [row.get(f"{PERTURB_PREFIX}{name}[{k}]") or 0.0
                      for k in range(3)]
            norms.append(float(np.linalg.norm(offset)))
        axes.append((f"perturb.{name}", f"|perturbation of {name}| [m]",
                     norms))
    return axes


def _positions(values):
    """x positions of parameter values: the numbers, or the index of each
    distinct value (names, lists) with its label."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool)
           for v in values):
        return np.array(values, dtype=float), None
    labels = []
    for value in values:
        if json.dumps(value) not in labels:
            labels.append(json.dumps(value))
    return np.array([labels.index(json.dumps(v)) for v in values],
                    dtype=float), labels


def _save(figure, folder, name):
    """Writes the figure; returns its name (sweep.md links it by name)."""
    return os.path.basename(save_figure(figure, folder, name, dpi=100))


def plot_final_errors(rows, folder):
    """Distribution of the final bearing error of each edge over the ok
    runs (box and every run as a dot, log scale)."""
    from matplotlib.figure import Figure
    columns = final_error_columns(rows)
    if not columns:
        return None
    figure = Figure(figsize=(max(5.0, 1.6 * len(columns) + 2), 4.2))
    ax = figure.add_subplot()
    data = [np.array([r[c] for r in rows if r.get(c) is not None], float)
            for c in columns]
    ax.boxplot(data, showfliers=False)
    rng = np.random.default_rng(0)
    for k, values in enumerate(data, start=1):
        ax.plot(k + rng.uniform(-0.12, 0.12, values.size), values, ".",
                alpha=0.6)
    ax.set_xticks(range(1, len(columns) + 1),
                  [_EDGE.match(c).group(1) for c in columns])
    if all(v.size and v.min() > 0 for v in data) and \
            max(v.max() for v in data) > 20 * min(v.min() for v in data):
        ax.set_yscale("log")  # spread over more than a decade
    ax.set_ylabel("final bearing error (chord)")
    ax.set_title(f"final bearing error per edge ({len(rows)} runs)")
    return _save(figure, folder, "final_bearing_error.png")


def plot_against(name, label, values, rows, figures, folder):
    """Every main figure of the ok runs against one varied parameter:
    each run a dot, the mean per value a line."""
    from matplotlib.figure import Figure
    x, labels = _positions(values)
    columns = 2 if len(figures) > 1 else 1
    lines = math.ceil(len(figures) / columns)
    figure = Figure(figsize=(5.5 * columns, 3.2 * lines))
    for k, column in enumerate(figures):
        ax = figure.add_subplot(lines, columns, k + 1)
        y = np.array([np.nan if r.get(column) is None else r[column]
                      for r in rows], dtype=float)
        ax.plot(x, y, "o", alpha=0.6)
        distinct = np.unique(x[np.isfinite(y)])
        if distinct.size == 0:
            ax.text(0.5, 0.5, "no run has a value" + (
                " (none settled)" if column.endswith("settling_time_s")
                else ""), transform=ax.transAxes, ha="center")
        elif distinct.size < len(rows):
            ax.plot(distinct, [np.nanmean(y[x == v]) for v in distinct],
                    "-", color="k", lw=1, label="mean")
            ax.legend(loc="best", fontsize=8)
        if labels:
            ax.set_xticks(range(len(labels)), labels, rotation=20,
                          fontsize=8)
        ax.set_xlabel(label)
        ax.set_title(column, fontsize=9)
    slug = re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")
    return _save(figure, folder, f"against_{slug}.png")


def write_sweep_report(sweep, rows, folder):
    """Writes sweep.json, sweep.md and the figures; returns the paths."""
    stats = aggregate(sweep, rows)
    json_path = os.path.join(folder, "sweep.json")
    write_atomically(json_path, json.dumps(stats, indent=2))
    ok = [r for r in rows if r["status"] == STATUS_OK]
    figures = main_figures(ok)
    images = []
    if ok:
        images.append(plot_final_errors(ok, folder))
        for name, label, values in _varied(sweep, ok):
            images.append(plot_against(name, label, values, ok, figures,
                                       folder))
    md_path = os.path.join(folder, "sweep.md")
    write_atomically(md_path, _markdown(sweep, stats, images))
    return [json_path, md_path] + [os.path.join(folder, i) for i in images
                                   if i]


def _markdown(sweep, stats, images):
    total = stats["all"]
    lines = [f"# Sweep {sweep.name}", "",
             f"Scenario `{sweep.scenario}`, {sweep.duration:g} s per run, "
             f"seeds {', '.join(map(str, sweep.seeds))}; "
             f"{len(sweep.points)} parameter points, {total['runs']} runs: "
             f"{total['ok']} ok, {total['failed']} failed, "
             f"{total['rejected']} rejected.", ""]
    if sweep.perturb:
        lines += ["Initial positions perturbed per run (uniform, "
                  "half-widths [m]): " + ", ".join(
                      f"{name} {list(h)}" for name, h in
                      sweep.perturb.items()), ""]
    finals = [n for n in total["figures"]
              if n.endswith(".bearing_error.final")]
    header = sweep.parameters + ["runs", "success"] + [
        f"{_EDGE.match(n).group(1)} final (mean ± std, worst)"
        for n in finals]
    lines += ["| " + " | ".join(header) + " |",
              "|" + " --- |" * len(header)]
    for point in stats["points"]:
        cells = [_fmt(point["params"][p]) for p in sweep.parameters]
        cells += [str(point["runs"]), _fmt(point["success_rate"])]
        for name in finals:
            s = point["figures"].get(name)
            cells.append("-" if not s or s["mean"] is None else
                         f"{s['mean']:.3g} ± {s['std']:.2g}, "
                         f"{s['worst']:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    problems = [(p["point"], e) for p in stats["points"]
                for e in p.get("errors", [])]
    if problems:
        lines += ["", "Rejected or failed runs:", ""]
        lines += [f"* point {k}: {error}" for k, error in problems]
    lines += ["", "All ok runs together (mean, std, p95, worst):", "",
              "| figure | mean | std | p95 | worst |",
              "| --- | --- | --- | --- | --- |"]
    for name, s in total["figures"].items():
        lines.append(f"| {name} | {_fmt(s['mean'])} | {_fmt(s['std'])} | "
                     f"{_fmt(s['p95'])} | {_fmt(s['worst'])} |")
    lines.append("")
    lines += [f"![{image}]({image})" for image in images if image]
    lines.append("")
    return "\n".join(lines)
