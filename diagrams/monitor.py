"""Stops a run before its quadrotors' Euler angles break down (issue 16).

The quadrotor state is roll-pitch-yaw; the Euler rates have 1/cos(pitch)
and the tracker's thrust 1/(cos phi cos theta), so at |pitch| = pi/2 the
state becomes NaN. `attitude_monitor` is a `Simulator` monitor that stops
the run with `EulerSingularityError`, naming the agent and the time, when a
quadrotor's |pitch| passes `PITCH_LIMIT` or any plant state is not finite;
nothing downstream ever sees a NaN.
"""

import math

import numpy as np
from pydrake.systems.framework import EventStatus

#: |pitch| [rad] at which a run stops: 0.1 rad short of the singularity.
PITCH_LIMIT = np.pi / 2 - 0.1


class EulerSingularityError(RuntimeError):
    """A run stopped at an Euler singularity or a non-finite state (the
    command line exits with 3)."""


def _state_offsets(diagram, agents):
    """Where each analytic plant's state sits in the root's continuous
    state: a probe context holding 0, 1, 2, ... shows it (its `state`
    output is that slice). None for the others (a multibody quadrotor's
    state is computed from its plant's)."""
    probe = diagram.CreateDefaultContext()
    size = probe.num_continuous_states()
    probe.SetContinuousState(np.arange(size, dtype=float))
    offsets = {}
    for name, handles in agents.items():
        x = handles.system.GetOutputPort("state").Eval(
            handles.system.GetMyContextFromRoot(probe))
        start = int(x[0]) if x.size and x[0] >= 0 else -1
        offsets[name] = start if handles.spec.plant != "multibody" and \
            start >= 0 and start + x.size <= size and np.array_equal(
                x, np.arange(start, start + x.size)) else None
    return offsets


def attitude_monitor(built):
    """The monitor for `Simulator.set_monitor` over the plants of `built`
    (a `BuiltScenario`); its message starts with "euler singularity"."""
    # The agents' `state` outputs: the same 12-state layout for the
    # analytic and the multibody quadrotor.
    diagram = built.diagram
    offsets = _state_offsets(diagram, built.agents)
    states = [(name, handles.system.GetOutputPort("state"), handles.system,
               handles.spec.kind == "quadrotor")
              for name, handles in built.agents.items()]
    # Every step, the analytic plants at once from the root's continuous
    # state (one copy; a port evaluation per agent cost 5x more); the
    # agents' ports only when that finds something, and for the others.
    pitches = [offsets[name] + 4 for name, _, _, quadrotor in states
               if quadrotor and offsets[name] is not None]
    others = [entry for entry in states if offsets[entry[0]] is None]

    def check(root_context, agents):
        for name, port, system, quadrotor in agents:
            x = port.Eval(system.GetMyContextFromRoot(root_context))
            if not np.isfinite(x).all():
                return EventStatus.Failed(diagram, (
                    f"euler singularity: {name} has a non-finite state at "
                    f"t = {root_context.get_time():.3f} s"))
            if quadrotor and abs(x[4]) > PITCH_LIMIT:
                return EventStatus.Failed(diagram, (
                    f"euler singularity: {name} reached pitch {x[4]:.3f} rad "
                    f"(|pitch| > {PITCH_LIMIT:.3f}, near pi/2) at "
                    f"t = {root_context.get_time():.3f} s"))
        return None

    def monitor(root_context):
        x = root_context.get_continuous_state_vector().CopyToVector()
        # Non-finite anywhere (a filter's state too: then so is the sum, or
        # it overflowed, which the check below clears) or a steep pitch:
        # the per-agent check says whose, if a plant's.
        if not math.isfinite(x.sum()) or any(
                abs(x[i]) > PITCH_LIMIT for i in pitches):
            failed = check(root_context, states)
        else:
            failed = check(root_context, others) if others else None
        return failed or EventStatus.Succeeded()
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
