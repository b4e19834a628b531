"""Times the analytic and the multibody quadrotor on the same open-loop run.

    python examples/compare_quadrotor_plants.py [--duration 10] [--agents 1]

Each plant flies `agents` quadrotors near hover (small constant torques)
with the scenarios' default integrator (RK3, fixed 1-ms steps) while a
logger reads every agent's 12-state every 1 ms, as a follower's MPC does.
Prints one JSON object: wall times, their ratio and the largest state
difference at the end.
"""

import argparse
import json
import time

import numpy as np
from pydrake.systems.analysis import (
    ApplySimulatorConfig,
    Simulator,
    SimulatorConfig,
)
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from bearing_formation.systems.multibody_quadrotor import MultibodyQuadrotors
from bearing_formation.systems.quadrotor import QuadrotorParams, make_quadrotor

SCENARIO_INTEGRATOR = SimulatorConfig(integration_scheme="runge_kutta3",
                                      max_step_size=1e-3,
                                      use_error_control=False)


def _initial_state(k):
    x0 = np.zeros(12)
    x0[:3] = [0.5 * k, 0.0, 1.0]
    return x0


def run(kind, duration, agents=1, state_period=1e-3):
    """Simulates `agents` quadrotors of `kind` ('analytic' or 'multibody');
    returns (wall time [s], final 12-states)."""
    builder = DiagramBuilder()
    wrench = np.array([1e-3, -1e-3, 5e-4, QuadrotorParams().hover_thrust])
    source = builder.AddNamedSystem("wrench", ConstantVectorSource(wrench))
    names = [f"uav_{k}" for k in range(agents)]
    if kind == "analytic":
        systems = [builder.AddNamedSystem(n, make_quadrotor(name=n))
                   for n in names]
    else:
        team = MultibodyQuadrotors(builder)
        systems = [team.AddQuadrotor(n) for n in names]
        team.Finalize()
    for system in systems:
        builder.Connect(source.get_output_port(), system.GetInputPort("wrench"))
        LogVectorOutput(system.GetOutputPort("state"), builder, state_period)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    for k, system in enumerate(systems):
        if kind == "analytic":
            system.GetSubsystemByName("plant").GetMyMutableContextFromRoot(
                context).SetContinuousState(_initial_state(k))
        else:
            system.SetState(context, _initial_state(k))
    simulator = Simulator(diagram, context)
    ApplySimulatorConfig(SCENARIO_INTEGRATOR, simulator)
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(duration)
    wall = time.perf_counter() - start
    states = np.array([s.GetOutputPort("state").Eval(
        s.GetMyContextFromRoot(context)) for s in systems])
    return wall, states


def compare(duration=10.0, agents=1):
    analytic_time, analytic = run("analytic", duration, agents)
    multibody_time, multibody = run("multibody", duration, agents)
    return {
        "duration_s": duration, "agents": agents,
        "analytic_wall_s": round(analytic_time, 4),
        "multibody_wall_s": round(multibody_time, 4),
        "multibody_over_analytic": round(multibody_time / analytic_time, 3),
        "max_state_difference": float(np.max(np.abs(analytic - multibody))),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--agents", type=int, default=1)
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration must be positive, got {args.duration}")
    if args.agents < 1:
        parser.error(f"--agents must be at least 1, got {args.agents}")
    print(json.dumps(compare(args.duration, args.agents)))


if __name__ == "__main__":
    main()
