"""Times IPOPT or SNOPT on the follower OCP from its two starts.

    python examples/compare_nlp_starts.py [--solver ipopt] [--steps 21]
        [--duration 0.3]

Records the quadrotor follower's problems over the first `duration`
seconds of `uav-uav` (the default backend), then solves `steps` of them,
spread over the run, with `SingleShootingBackend` started from the
shifted plan ("plan") and from the step's QP solution ("qp", the
default), the two alternated on each problem (thread CPU time, as the
README's A/B). Each solution is compared with the Gauss-Newton SQP
iterated to convergence on the same problem. Prints one JSON object per
start: median and largest step time [ms], median and largest number of
cost evaluations, largest relative input difference from the SQP.
"""

import argparse
import json
import time

import numpy as np

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.systems.mpc.follower import (
    StepRecorder,
    WarmStart,
    limit_blas_threads,
)
from bearing_formation.systems.mpc.single_shooting import (
    SingleShootingBackend,
)
from bearing_formation.systems.mpc.solvers import converged_sqp


def recorded_problems(duration):
    """The quadrotor follower's (x0, params, reference, plan) per step of
    `uav-uav` over `duration` seconds."""
    built = build(get_scenario("uav-uav"))
    mpc = built.mpcs["uav_follower"]
    mpc.recorder = StepRecorder(keep_problems=True)
    built.simulate(duration + 1e-9)
    return mpc.recorder.problems


def converged_inputs(mpc, problem):
    """U of the Gauss-Newton SQP iterated from the step's guess."""
    x0, params, reference, plan = problem
    X, U = mpc._guess(plan, x0, reference)
    return converged_sqp(mpc.qp, x0, X, U, params, reference)[1]


def compare(solver="ipopt", steps=21, duration=0.3):
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    limit_blas_threads()
    problems = recorded_problems(duration)
    picks = np.linspace(0, len(problems) - 1, min(steps, len(problems)))
    mpcs = {}
    for start in SingleShootingBackend.STARTS:
        mpc = build(get_scenario("uav-uav").with_mpc_settings(
            solver=solver)).mpcs["uav_follower"]
        mpc.backend = SingleShootingBackend(mpc.qp, solver, start=start)
        mpcs[start] = mpc
    times = {start: [] for start in mpcs}
    evaluations = {start: [] for start in mpcs}
    errors = {start: [] for start in mpcs}
    for i, k in enumerate(picks.astype(int)):
        exact = converged_inputs(mpcs["plan"], problems[k])
        for start in (list(mpcs) if i % 2 == 0 else list(mpcs)[::-1]):
            begin = time.thread_time()
            _, plan, _, count = mpcs[start].step(*problems[k], WarmStart())
            times[start].append(time.thread_time() - begin)
            evaluations[start].append(count)
            U = mpcs[start].qp.split(plan[1:])[1]
            errors[start].append(float(np.max(
                np.abs(U - exact) / (1.0 + np.abs(exact)))))
    return {start: {
        "median_ms": float(1e3 * np.median(times[start])),
        "max_ms": float(1e3 * np.max(times[start])),
        "evaluations_median": float(np.median(evaluations[start])),
        "evaluations_max": int(np.max(evaluations[start])),
        "max_error_from_sqp": float(np.max(errors[start])),
        "steps": len(times[start])} for start in mpcs}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default="ipopt",
                        choices=("ipopt", "snopt"))
    parser.add_argument("--steps", type=int, default=21)
    parser.add_argument("--duration", type=float, default=0.3)
    args = parser.parse_args()
    print(json.dumps(compare(args.solver, args.steps, args.duration),
                     indent=2))


if __name__ == "__main__":
    main()
