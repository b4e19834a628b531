"""What the clearance rows cost: a scenario with its rows (the default)
beside the same scenario with `clearance: false`, in one process.

    python examples/clearance_cost.py [--scenario team] [--start 5]
                                      [--stop 7] [--full-rti]

Both diagrams are simulated to `--start`, then advanced alternately in
0.1-s chunks to `--stop` (so both see the same machine load), timing the
thread's CPU. Prints one JSON object: per variant the CPU per simulated
ms of the whole diagram and, per follower MPC, the median and p95 of its
step times [ms] over the window.
"""

import argparse
import json
import os
import time

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.monitor import attitude_monitor
from bearing_formation.systems.mpc.follower import (StepRecorder,
                                                    limit_blas_threads)

CHUNK_S = 0.1


def simulator(scenario, start):
    built = build(scenario)
    sim = Simulator(built.diagram)
    ApplySimulatorConfig(scenario.simulator.config(), sim)
    context = sim.get_mutable_context()
    built.diagram.SetRandomContext(context, RandomGenerator(0))
    built.set_initial_conditions(context)
    sim.set_monitor(attitude_monitor(built))
    sim.Initialize()
    sim.AdvanceTo(start)
    for mpc in built.mpcs.values():  # the window's steps only
        mpc.recorder = StepRecorder()
    return built, sim


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="team")
    parser.add_argument("--start", type=float, default=5.0)
    parser.add_argument("--stop", type=float, default=7.0)
    parser.add_argument("--full-rti", action="store_true",
                        help="Jacobians every step (jacobian_interval 1)")
    args = parser.parse_args()
    if not 0.0 <= args.start < args.stop:
        parser.error(f"need 0 <= --start < --stop, got {args.start}, "
                     f"{args.stop}")
    limit_blas_threads()
    scenario = get_scenario(args.scenario)
    if args.full_rti:
        scenario = scenario.with_mpc_settings(jacobian_interval=1)
    runs = {"rows": simulator(scenario, args.start),
            "no_rows": simulator(scenario.with_mpc_settings(clearance=False),
                                 args.start)}
    cpu = {name: 0.0 for name in runs}
    time_s, order = args.start, list(runs)
    while time_s < args.stop - 1e-9:
        until = min(args.stop, time_s + CHUNK_S)
        for name in order:
            begin = time.thread_time()
            runs[name][1].AdvanceTo(until)
            cpu[name] += time.thread_time() - begin
        order.reverse()
        time_s = until
    out = {"scenario": args.scenario, "window_s": [args.start, args.stop],
           "full_rti": args.full_rti, "load": os.getloadavg()[0]}
    for name, (built, _) in runs.items():
        steps = {mpc_name: np.asarray(mpc.recorder.step_times) * 1e3
                 for mpc_name, mpc in built.mpcs.items()}
        out[name] = {
            "cpu_ms_per_sim_ms": cpu[name] / (args.stop - args.start),
            "step_median_ms": {n: float(np.median(t)) for n, t in
                               steps.items()},
            "step_p95_ms": {n: float(np.percentile(t, 95)) for n, t in
                            steps.items()}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
