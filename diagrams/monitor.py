"""Stops a run before its quadrotors' Euler angles break down (issue 16).

The quadrotor state is roll-pitch-yaw; the Euler rates have 1/cos(pitch)
and the tracker's thrust 1/(cos phi cos theta), so at |pitch| = pi/2 the
state becomes NaN. `attitude_monitor` is a `Simulator` monitor that stops
the run with `EulerSingularityError`, naming the agent and the time, when a
quadrotor's |pitch| passes `PITCH_LIMIT` or any plant state is not finite;
nothing downstream ever sees a NaN.
"""

import numpy as np
from pydrake.systems.framework import EventStatus

#: |pitch| [rad] at which a run stops: 0.1 rad short of the singularity.
PITCH_LIMIT = np.pi / 2 - 0.1


class EulerSingularityError(RuntimeError):
    """A run stopped at an Euler singularity or a non-finite state (the
    command line exits with 3)."""


def attitude_monitor(built):
    """The monitor for `Simulator.set_monitor` over the plants of `built`
    (a `BuiltScenario`); its message starts with "euler singularity"."""
    # The agents' `state` outputs: the same 12-state layout for the
    # analytic and the multibody quadrotor. `build` exports them from the
    # root ("{agent}.state"): evaluated on the root context, no
    # GetMyContextFromRoot per agent and step (that cost as much as the
    # checks).
    diagram = built.diagram
    states = []
    for name, handles in built.agents.items():
        root_port = f"{name}.state"
        port = diagram.GetOutputPort(root_port) \
            if diagram.HasOutputPort(root_port) else None
        states.append((name, port, handles.system,
                       handles.spec.kind == "quadrotor"))

    def monitor(root_context):
        for name, port, system, quadrotor in states:
            if port is None:
                x = system.GetOutputPort("state").Eval(
                    system.GetMyContextFromRoot(root_context))
            else:
                x = port.Eval(root_context)
            if not np.isfinite(x).all():
                return EventStatus.Failed(diagram, (
                    f"euler singularity: {name} has a non-finite state at "
                    f"t = {root_context.get_time():.3f} s"))
            if quadrotor and abs(x[4]) > PITCH_LIMIT:
                return EventStatus.Failed(diagram, (
                    f"euler singularity: {name} reached pitch {x[4]:.3f} rad "
                    f"(|pitch| > {PITCH_LIMIT:.3f}, near pi/2) at "
                    f"t = {root_context.get_time():.3f} s"))
        return EventStatus.Succeeded()
    return monitor


def advance(simulator, time):
    """`simulator.AdvanceTo(time)`, raising `EulerSingularityError` when the
    monitor stops the run."""
    try:
        simulator.AdvanceTo(time)
    except RuntimeError as error:
        message = str(error)
        if "euler singularity" not in message:
            raise
        start = message.index("euler singularity")
        raise EulerSingularityError(message[start:].splitlines()[0]) \
            from None
