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
from pydrake.solvers import (
    ClarabelSolver,
    IpoptSolver,
    MathematicalProgram,
    OsqpSolver,
    SnoptSolver,
)

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.generated_team import (
    follower_kinds,
    generated_team,
)
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.systems.mpc.follower import StepRecorder, WarmStart
from bearing_formation.systems.mpc.solvers import NLP_SOLVERS, QP_SOLVERS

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


def replay(mpc, problems, jacobian_interval):
    """Steps `mpc` through recorded `problems` in order, one `WarmStart`
    carried along as in the closed loop, with its Jacobians refreshed every
    `jacobian_interval` steps; returns the `StepRecorder` of the replay."""
    saved = mpc.jacobian_interval, mpc.recorder
    mpc.jacobian_interval, mpc.recorder = jacobian_interval, StepRecorder(
        detail=True)
    warm = WarmStart()
    try:
        for x0, params, reference, plan in problems:
            mpc.step(x0, params, reference, plan, warm)
        return mpc.recorder
    finally:
        mpc.jacobian_interval, mpc.recorder = saved


def _medians(record, n=None):
    """{median, p95, linearize_median, solve_median} [ms] of a recorder."""
    return dict(
        {k: v for k, v in _percentiles(record.step_times[:n]).items()
         if k != "max"},
        linearize_median=float(1e3 * np.median(record.linearize_times[:n])),
        solve_median=float(1e3 * np.median(record.solve_times[:n])))


def bench_mpc(steps, baseline_steps):
    """Closed-loop MPC steps of the team at thesis settings (N = 80,
    Ts = 1 ms); the naive baseline and the full real-time iteration
    (Jacobians every step) on the same problems. Returns the report's
    `mpc_step_ms`, `baseline_step_ms`, `speedup_vs_baseline` and
    `full_rti`, and by kind the MPC and its recorded problems."""
    built = build(get_scenario("team"))
    for mpc in built.mpcs.values():
        mpc.recorder = StepRecorder(keep_problems=True)
    run = built.simulate(steps * 0.001 + 1e-9)
    report, baseline, speedup, full = {}, {}, {}, {}
    recorded = {}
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
        recorded[kind] = (mpc, problems)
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
        rti = replay(mpc, problems, 1)
        # The default interval replayed the same way: how far a replay (a
        # tight loop, warm caches) is from the closed-loop median above.
        default = replay(mpc, problems, mpc.jacobian_interval)
        full[kind] = dict(
            _medians(rti), steps=len(rti.step_times),
            qp_iterations_median=float(np.median(rti.iterations))
            if rti.iterations else None,
            replayed_default_median=_medians(default)["median"])
    return {"mpc_step_ms": report, "baseline_step_ms": baseline,
            "speedup_vs_baseline": speedup, "full_rti": full}, recorded


def timed_run(scenario, duration, repeats=1):
    """{sim_s, wall_s, realtime_factor, cpu_s} of one run of `scenario`
    (built first, untimed; wall and CPU time of the simulation alone, CPU
    time to see through a busy machine), and the `Run`. With `repeats` >
    1 the built diagram runs that many times from its initial state (the
    same run each time) and the fastest counts, as `timeit` does: on a
    shared VM a short run's time is mostly the hiccups it met;
    ``wall_s_runs`` lists every run's."""
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be a positive integer, got "
                         f"{repeats!r}")
    built = build(scenario)
    best, walls = None, []
    for _ in range(repeats):
        cpu = time.process_time()
        run = built.simulate(duration)
        cpu = time.process_time() - cpu
        walls.append(float(run.wall_time))
        if best is None or run.wall_time < best[0].wall_time:
            best = run, cpu
    run, cpu = best
    row = {"sim_s": float(duration), "wall_s": float(run.wall_time),
           "realtime_factor": float(duration / run.wall_time),
           "cpu_s": float(cpu)}
    if repeats > 1:
        row["wall_s_runs"] = walls
    return row, run


def bench_team(duration, scenario=None):
    """The default team (or `scenario`) for `duration` s: its speed, the
    process's peak memory so far and every MPC step of the run."""
    row, run = timed_run(scenario or get_scenario("team"), duration)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Every step of every follower MPC over the whole run.
    steps = {name: {key: 1e3 * value
                    for key, value in stats["step_time_s"].items()}
             for name, stats in run.mpc_stats.items()}
    return dict(row, peak_rss_mb=float(peak_kb / 1024.0), mpc_step_ms=steps,
                mpc_failures={n: s["failures"]
                              for n, s in run.mpc_stats.items()})


SCALING_FOLLOWERS = (1, 3, 6, 12)
#: Runs of each generated team with --quick (its 0.3-s runs take 0.15-1.7
#: s: one hiccup of this VM moved the spread from 9 % to 31 %); the
#: full bench's 2-s runs once each.
SCALING_REPEATS = 3


def bench_scaling(duration, followers=SCALING_FOLLOWERS, repeats=1):
    """Generated teams (`generated_team`) of each count of `followers`,
    `duration` s each (the fastest of `repeats` runs, `timed_run`): speed
    and wall / CPU seconds per follower and simulated second."""
    rows = []
    for n in followers:
        row, run = timed_run(generated_team(n), duration, repeats)
        kinds = follower_kinds(n)
        rows.append(dict(
            row, followers=n, quadrotors=kinds.count("quadrotor"),
            unicycles=kinds.count("unicycle"),
            wall_per_follower_s=row["wall_s"] / n / duration,
            cpu_per_follower_s=row["cpu_s"] / n / duration,
            mpc_failures=sum(s["failures"] for s in run.mpc_stats.values())))
    return rows


def scaling_spread(rows, smallest=3):
    """max / min - 1 of the wall and CPU seconds per follower and
    simulated second over the teams of at least `smallest` followers (the
    target: within 20 % from 3 to 12), or None with fewer than two."""
    rows = [r for r in rows if r["followers"] >= smallest]
    if len(rows) < 2:
        return None
    return {key: float(max(r[key] for r in rows)
                       / min(r[key] for r in rows) - 1.0)
            for key in ("wall_per_follower_s", "cpu_per_follower_s")}


#: The backends timed by `bench_solvers`, the NLPs last.
SOLVER_BACKENDS = QP_SOLVERS + NLP_SOLVERS


def _solver_unavailable(name):
    """Why Drake's solver behind backend `name` cannot run here, or None."""
    solver = {"drake-osqp": OsqpSolver, "clarabel": ClarabelSolver,
              "ipopt": IpoptSolver, "snopt": SnoptSolver}.get(name)
    if solver is None:
        return None
    solver = solver()
    if not solver.available():
        return f"{solver.solver_id().name()} is not built into this Drake"
    if not solver.enabled():
        return f"{solver.solver_id().name()} is not enabled (license?)"
    return None


def bench_solvers(problems, steps, nlp_steps, budget_s,
                  backends=SOLVER_BACKENDS):
    """Every backend on the quadrotor follower (`uav-uav`'s, the team's
    settings) replayed through the first recorded `problems` of the team:
    `steps` each (`nlp_steps` for the NLPs), fewer when `budget_s` seconds
    run out (at least one). The QP backends take one untimed step first
(imports, caches)."""
    report = {}
    for name in backends:
        reason = _solver_unavailable(name)
        if reason is not None:
            report[name] = {"skipped": reason}
            continue
        scenario = get_scenario("uav-uav").with_mpc_settings(solver=name)
        try:
            mpc = build(scenario).mpcs["uav_follower"]
        except Exception as error:  # noqa: BLE001 (reported, not fatal)
            report[name] = {"skipped": f"{type(error).__name__}: {error}"}
            continue
        count = min(nlp_steps if name in NLP_SOLVERS else steps,
                    len(problems))
        if name not in NLP_SOLVERS:  # (an NLP step is 150-250 ms)
            mpc.step(*problems[0], WarmStart())
        mpc.recorder, warm = StepRecorder(), WarmStart()
        solved, deadline = 0, time.perf_counter() + budget_s
        for x0, params, reference, plan in problems[:count]:
            solved += mpc.step(x0, params, reference, plan, warm)[2]
            if time.perf_counter() > deadline:
                break
        times = mpc.recorder.step_times
        report[name] = dict(
            {k: v for k, v in _percentiles(times).items() if k != "max"},
            steps=len(times), solved=int(solved))
    return report


def bench_flops(full_rti, mpcs):
    """kind -> {mflop_per_step, achieved_gflops}: the work of a full
    real-time iteration as the kernels do it (`ocp.flop_counts`: RK4
    sensitivities, Gauss-Newton blocks, and one Riccati factorisation and
    solve per median QP iteration) and what the measured `full_rti` median
    makes of it (MFLOP / ms = GFLOP/s)."""
    from bearing_formation.systems.mpc.ocp import flop_counts
    report = {}
    for kind, row in full_rti.items():
        mpc = mpcs[kind]
        parts = flop_counts(mpc.qp)
        iterations = max(1.0, row["qp_iterations_median"] or 1.0)
        mflop = parts["sensitivities"] + parts["gauss_newton"] + \
            iterations * (parts["factor"] + parts["solve"])
        report[kind] = dict(
            mflop_per_step=float(mflop),
            achieved_gflops=float(mflop / row["median"]),
            qp_iterations=float(iterations), nx=mpc.model.nx,
            nu=mpc.model.nu, horizon=mpc.qp.N,
            **{f"{key}_mflop": float(value) for key, value in parts.items()
               if key != "total"})
    return report


def run_bench(steps=1000, duration=50.0, quick=False, scaling_duration=2.0,
              solver_steps=300, baseline_steps=None,
              scaling_followers=SCALING_FOLLOWERS, backends=SOLVER_BACKENDS):
    """The whole report (see the README's `formation bench`). `quick`
    caps it to fit in a minute: 500 MPC steps (30 of them for the naive
    baseline), 2-s and 1-s team runs, 0.3-s generated teams (the fastest
    of three runs each: `SCALING_REPEATS`) and 100 solver steps (one for
    an NLP)."""
    nlp_steps, budget = max(1, solver_steps // 10), 30.0
    if quick:
        steps, duration = min(steps, 500), min(duration, 2.0)
        scaling_duration = min(scaling_duration, 0.3)
        solver_steps, nlp_steps, budget = min(solver_steps, 100), 1, 1.5
    if baseline_steps is None:
        baseline_steps = 30 if quick else 300
    sections = {}  # wall time of each part [s], to keep --quick in budget

    def timed(key, function, *args):
        start = time.perf_counter()
        value = function(*args)
        sections[key] = time.perf_counter() - start
        return value

    mpc, problems = timed("mpc", bench_mpc, steps, baseline_steps)
    team = timed("team", bench_team, duration)
    full = timed("team_full_rti", bench_team,
                 min(duration, 1.0) if quick else duration,
                 get_scenario("team").with_mpc_settings(jacobian_interval=1))
    scaling = timed("scaling", bench_scaling, scaling_duration,
                    scaling_followers, SCALING_REPEATS if quick else 1)
    solvers = timed("solvers", bench_solvers, problems["quadrotor"][1],
                    solver_steps, nlp_steps, budget, backends)
    report = dict(
        mpc, team=team,
        team_full_rti={key: full[key] for key in (
            "sim_s", "wall_s", "realtime_factor", "cpu_s", "mpc_step_ms",
            "mpc_failures")},
        scaling=scaling, scaling_spread=scaling_spread(scaling),
        solvers=solvers, machine=machine(),
        settings={"horizon": 80, "period_s": 0.001, "steps": steps,
                  "quick": quick, "scaling_duration_s": scaling_duration,
                  "scaling_repeats": SCALING_REPEATS if quick else 1,
                  "solver_steps": solver_steps, "nlp_steps": nlp_steps,
                  "section_wall_s": sections})
    report["flops"] = bench_flops(report["full_rti"], {
        kind: mpc for kind, (mpc, _) in problems.items()})
    return report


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
    lines.append("full real-time iteration (Jacobians every step, the "
                 "same problems replayed) [ms]")
    lines.append(f"{'kind':10s} {'median':>8s} {'p95':>8s} "
                 f"{'linearize':>10s} {'solve':>8s} {'replayed default':>17s}"
                 f" {'MFLOP':>7s} {'GFLOP/s':>8s}")
    for kind, row in report["full_rti"].items():
        flops = report["flops"][kind]
        lines.append(
            f"{kind:10s} {row['median']:8.3f} {row['p95']:8.3f} "
            f"{row['linearize_median']:10.3f} {row['solve_median']:8.3f} "
            f"{row['replayed_default_median']:17.3f} "
            f"{flops['mflop_per_step']:7.2f} {flops['achieved_gflops']:8.2f}")
    for key, label in (("team", "team"),
                       ("team_full_rti", "team, Jacobians every step")):
        team = report[key]
        line = (f"{label}: {team['sim_s']:g} s simulated in "
                f"{team['wall_s']:.1f} s (real-time factor "
                f"{team['realtime_factor']:.2f}; CPU {team['cpu_s']:.1f} s)")
        if "peak_rss_mb" in team:
            line += f", peak memory {team['peak_rss_mb']:.0f} MB"
        lines.append(line)
        lines.append("  every MPC step of that run [ms]: " + "; ".join(
            f"{name} median {row['median']:.3f}, p95 {row['p95']:.3f}, "
            f"max {row['max']:.1f}"
            for name, row in team["mpc_step_ms"].items()))
    lines.append("scaling (generated teams): followers, simulated [s], wall "
                 "[s], real-time factor, wall and CPU [s] per follower and "
                 "simulated second")
    for row in report["scaling"]:
        lines.append(
            f"  {row['followers']:3d} ({row['quadrotors']} quadrotors) "
            f"{row['sim_s']:5.2f} {row['wall_s']:7.2f} "
            f"{row['realtime_factor']:6.2f} {row['wall_per_follower_s']:7.3f}"
            f" {row['cpu_per_follower_s']:7.3f}")
    spread = report["scaling_spread"]
    if spread is not None:
        lines.append(f"  spread from 3 followers on: wall "
                     f"{100 * spread['wall_per_follower_s']:.0f} %, CPU "
                     f"{100 * spread['cpu_per_follower_s']:.0f} % (target "
                     "20 %)")
    lines.append("backends on the quadrotor follower [ms]: " + "; ".join(
        f"{name} skipped ({row['skipped']})" if "skipped" in row else
        f"{name} median {row['median']:.3f}, p95 {row['p95']:.3f} "
        f"({row['solved']}/{row['steps']} solved)"
        for name, row in report["solvers"].items()))
    lines.append("bench parts [wall s]: " + ", ".join(
        f"{key} {value:.1f}"
        for key, value in report["settings"]["section_wall_s"].items()))
    m = report["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores; "
                 + ", ".join(f"{k} {v}" for k, v in m["versions"].items()))
    return "\n".join(lines)
