"""`formation bench`: how fast the follower MPCs and the team simulation
are on this machine, against the naive baseline a Drake user would write
first (a MathematicalProgram rebuilt every step, solved by Drake's
OsqpSolver)."""

import os
import platform
import resource
import time
from importlib import metadata

import numpy as np
from pydrake.solvers import MathematicalProgram, OsqpSolver

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.systems.mpc.follower import StepRecorder

KINDS = {"quadrotor": "uav_follower", "unicycle": "ugv_1"}


def _percentiles(times_s):
    ms = 1e3 * np.asarray(times_s)
    return {"median": float(np.median(ms)),
            "p95": float(np.percentile(ms, 95)), "max": float(np.max(ms))}


def naive_step(mpc, problem):
    """What a first Drake implementation does every step: linearise, build
    a new MathematicalProgram from the QP and solve it with OsqpSolver."""
    x0, params, reference, plan = problem
    qp = mpc.qp
    X, U = mpc._guess(plan, x0, reference)
    qp.linearize(x0, X, U, params, reference, True)
    prog = MathematicalProgram()
    z = prog.NewContinuousVariables(qp.n, "z")
    prog.AddQuadraticCost(qp.hessian(), qp.q, z, is_convex=True)
    prog.AddLinearConstraint(qp.A_layout.csc(), qp.lower, qp.upper, z)
    result = OsqpSolver().Solve(prog)
    return result.is_success()


def machine():
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {}
    for package in ("drake", "numpy", "scipy", "numba", "osqp",
                    "bearing-formation"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {"cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(), "versions": versions}


def bench_mpc(steps, baseline_steps):
    """Closed-loop MPC steps of the team at thesis settings (N = 80,
    Ts = 1 ms), and the naive baseline on the same problems."""
    built = build(get_scenario("team"))
    for mpc in built.mpcs.values():
        mpc.recorder = StepRecorder(keep_problems=True)
    run = built.simulate(steps * 0.001 + 1e-9)
    report, baseline, speedup = {}, {}, {}
    for kind, name in KINDS.items():
        mpc = built.mpcs[name]
        record = mpc.recorder
        n = min(steps, len(record.step_times))
        report[kind] = dict(
            _percentiles(record.step_times[:n]),
            linearize_median=float(1e3 * np.median(
                record.linearize_times[:n])),
            solve_median=float(1e3 * np.median(record.solve_times[:n])),
            qp_iterations_median=float(np.median(record.iterations[:n]))
            if record.iterations else None,
            steps=n, solver=mpc.solver_name,
            jacobian_interval=mpc.jacobian_interval,
            failures=run.mpc_stats[name]["failures"])
        problems = record.problems[:n]
        # The same states, spread over the run.
        picks = np.linspace(0, len(problems) - 1,
                            min(baseline_steps, len(problems))).astype(int)
        times = []
        for k in picks:
            start = time.perf_counter()
            naive_step(mpc, problems[k])
            times.append(time.perf_counter() - start)
        baseline[kind] = {"median": float(1e3 * np.median(times)),
                          "steps": len(times)}
        speedup[kind] = baseline[kind]["median"] / report[kind]["median"]
    return report, baseline, speedup


def bench_team(duration):
    built = build(get_scenario("team"))
    start = time.perf_counter()
    run = built.simulate(duration)
    wall = time.perf_counter() - start
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Every step of every follower MPC over the whole run.
    steps = {name: {key: 1e3 * value
                    for key, value in stats["step_time_s"].items()}
             for name, stats in run.mpc_stats.items()}
    return {"sim_s": float(duration), "wall_s": float(wall),
            "realtime_factor": float(duration / wall),
            "peak_rss_mb": float(peak_kb / 1024.0),
            "mpc_step_ms": steps,
            "mpc_failures": {n: s["failures"]
                             for n, s in run.mpc_stats.items()}}


def run_bench(steps=1000, duration=50.0, quick=False):
    if quick:
        steps, duration = min(steps, 500), min(duration, 2.0)
    baseline_steps = 100 if quick else 300
    mpc, baseline, speedup = bench_mpc(steps, baseline_steps)
    return {"mpc_step_ms": mpc, "baseline_step_ms": baseline,
            "speedup_vs_baseline": speedup, "team": bench_team(duration),
            "machine": machine(),
            "settings": {"horizon": 80, "period_s": 0.001, "steps": steps,
                         "quick": quick}}


def format_table(report):
    lines = ["follower MPC step [ms] at N = 80, Ts = 1 ms (team, closed loop)",
             f"{'kind':10s} {'median':>8s} {'p95':>8s} {'max':>8s} "
             f"{'linearize':>10s} {'solve':>8s} {'QP iters':>9s} "
             f"{'baseline':>9s} {'speed-up':>9s}"]
    for kind, row in report["mpc_step_ms"].items():
        iterations = row["qp_iterations_median"]
        lines.append(
            f"{kind:10s} {row['median']:8.3f} {row['p95']:8.3f} "
            f"{row['max']:8.3f} {row['linearize_median']:10.3f} "
            f"{row['solve_median']:8.3f} "
            f"{'-' if iterations is None else f'{iterations:.0f}':>9s} "
            f"{report['baseline_step_ms'][kind]['median']:9.3f} "
            f"{report['speedup_vs_baseline'][kind]:8.1f}x")
    team = report["team"]
    lines.append(f"team: {team['sim_s']:g} s simulated in "
                 f"{team['wall_s']:.1f} s (real-time factor "
                 f"{team['realtime_factor']:.2f}), peak memory "
                 f"{team['peak_rss_mb']:.0f} MB")
    lines.append("  every MPC step of that run [ms]: " + "; ".join(
        f"{name} median {row['median']:.3f}, p95 {row['p95']:.3f}, "
        f"max {row['max']:.1f}" for name, row in team["mpc_step_ms"].items()))
    m = report["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores; "
                 + ", ".join(f"{k} {v}" for k, v in m["versions"].items()))
    return "\n".join(lines)
