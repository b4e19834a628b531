"""Wires one follower MPC into a scenario's diagram: its bearing sensor,
the leader's message (with optional noise), its distance source and the
MPC itself. A follower sees only what this wiring gives it."""

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.systems.primitives import (
    Adder,
    ConstantVectorSource,
    MatrixGain,
    Multiplexer,
    RandomSource,
)

from bearing_formation.diagrams.fault_wiring import (
    add_bearing_faults,
    add_message_faults,
    add_mpc_faults,
)
from bearing_formation.systems.bearing import BearingSensor
from bearing_formation.systems.mpc import quadrotor_follower, unicycle_follower
from bearing_formation.systems.mpc.distance import DistanceEstimator, RelativeDistance
from bearing_formation.systems.mpc.quadrotor_follower import QuadrotorFollowerMpc
from bearing_formation.systems.mpc.unicycle_follower import UnicycleFollowerMpc


def _quadrotor_message(builder, name, follower, leader):
    """[v, w, rpy, tau, T] of a quadrotor leader."""
    select = np.zeros((9, 12))
    select[0:3, 6:9] = np.eye(3)  # v
    select[3:6, 9:12] = np.eye(3)  # w
    select[6:9, 3:6] = np.eye(3)  # rpy
    gain = builder.AddNamedSystem(f"{name}_leader_state_message",
                                  MatrixGain(select))
    mux = builder.AddNamedSystem(f"{name}_leader_message", Multiplexer([9, 4]))
    follower.link(leader, "state", gain.get_input_port())
    builder.Connect(gain.get_output_port(), mux.get_input_port(0))
    follower.link(leader, "applied_wrench", mux.get_input_port(1))
    return mux.get_output_port()


def _velocity_and_pose(builder, name, follower, leader):
    """The leader's [velocity (4), pose (4)], what messages select from."""
    mux = builder.AddNamedSystem(f"{name}_leader_signals", Multiplexer([4, 4]))
    follower.link(leader, "velocity", mux.get_input_port(0))
    follower.link(leader, "pose", mux.get_input_port(1))
    return mux.get_output_port()


def _level_leader_message(builder, name, follower, leader, hover_thrust):
    """[v, w, rpy, tau, T] for a leader without attitude or thrust (a
    unicycle): level, turning at its heading rate, hovering thrust."""
    signals = _velocity_and_pose(builder, name, follower, leader)
    select = np.zeros((9, 8))
    select[0:3, 0:3] = np.eye(3)  # v
    select[5, 3] = 1.0  # w_z = heading rate
    select[8, 7] = 1.0  # yaw = heading
    gain = builder.AddNamedSystem(f"{name}_leader_state_message",
                                  MatrixGain(select))
    builder.Connect(signals, gain.get_input_port())
    hover = builder.AddNamedSystem(
        f"{name}_leader_hover_wrench",
        ConstantVectorSource([0.0, 0.0, 0.0, hover_thrust]))
    message = builder.AddNamedSystem(f"{name}_leader_message",
                                     Multiplexer([9, 4]))
    builder.Connect(gain.get_output_port(), message.get_input_port(0))
    builder.Connect(hover.get_output_port(), message.get_input_port(1))
    return message.get_output_port()


def _unicycle_message(builder, name, follower, leader):
    """[v (3), heading rate, heading] of any leader."""
    signals = _velocity_and_pose(builder, name, follower, leader)
    select = np.zeros((5, 8))
    select[0:4, 0:4] = np.eye(4)
    select[4, 7] = 1.0
    gain = builder.AddNamedSystem(f"{name}_leader_message", MatrixGain(select))
    builder.Connect(signals, gain.get_input_port())
    return gain.get_output_port()


def _white_noise(builder, name, sigmas, size, period):
    """Gaussian white noise held for `period`, scaled per entry by
    `sigmas` into a vector of `size` (the first len(sigmas) entries)."""
    source = builder.AddNamedSystem(
        f"{name}_source",
        RandomSource(RandomDistribution.kGaussian, len(sigmas), period))
    scale = np.zeros((size, len(sigmas)))
    scale[:len(sigmas), :] = np.diag(sigmas)
    gain = builder.AddNamedSystem(f"{name}_scale", MatrixGain(scale))
    builder.Connect(source.get_output_port(), gain.get_input_port())
    return gain.get_output_port()


def _add_noise(builder, name, clean, noise):
    adder = builder.AddNamedSystem(name, Adder(2, clean.size()))
    builder.Connect(clean, adder.get_input_port(0))
    builder.Connect(noise, adder.get_input_port(1))
    return adder.get_output_port()


def _given(spec, *keys):
    """The settings among `keys` that the scenario sets (not None); the
    others keep the follower's defaults."""
    return {key: getattr(spec, key) for key in keys
            if getattr(spec, key) is not None}


#: The clearance a follower keeps when its scenario sets none [m].
DEFAULT_CLEARANCE = 0.1
#: Acceleration [m/s^2] at which a quadrotor's barrier demand ramps up.
QUADROTOR_RAMP = 2.0
#: Look-ahead of a unicycle's clearance point [m] (see `clearance.py`).
UNICYCLE_LOOK_AHEAD = 0.1
#: Cap of a unicycle's clearance multipliers: ten times its largest stage
#: weight (in `team-obstacles` its rows' peak at 3.3e3 round a pillar,
#: and reach the cap in one transient of ugv_2). At 1e5 and above, in `ugv-ugv` (the follower cannot back off its leader
#: as fast as the rows ask) the estimates grew to 7e4 and the box active
#: set stopped settling (370 failed steps in 5 s).
UNICYCLE_MAX_MULTIPLIER = 1.0e4


def clearance_rows(scenario, follower, leader):
    """The `ClearanceRows` of `follower` (an AgentSpec) following `leader`:
    every obstacle, the leader (seen through its bearing and d, its
    velocity from the message) and every other agent that broadcasts its
    position."""
    from bearing_formation.systems.mpc.clearance import (
        ClearanceRows, KnownBody)
    spec = follower.controller
    if spec.clearance is False:  # the thesis' cost: no rows at all
        return None
    neighbours = [KnownBody(a.name, a.body_radius) for a in scenario.agents
                  if a.broadcasts_position and a.name not in (
                      follower.name, leader.name)]
    return ClearanceRows(
        scenario.obstacles, follower.body_radius,
        DEFAULT_CLEARANCE if spec.clearance is None else spec.clearance,
        leader=KnownBody(leader.name, leader.body_radius),
        neighbours=neighbours,
        look_ahead=UNICYCLE_LOOK_AHEAD if follower.kind == "unicycle"
        else 0.0,
        ramp=QUADROTOR_RAMP if follower.kind == "quadrotor" else None,
        **({"max_multiplier": UNICYCLE_MAX_MULTIPLIER}
           if follower.kind == "unicycle" else {}))


def _neighbour_states(builder, built, follower, neighbours):
    """[p (3), v (3)] of each broadcasting agent, stacked (each through an
    input of the follower's subdiagram, like its leader's signals)."""
    name = follower.name
    mux = builder.AddNamedSystem(f"{name}_neighbour_states",
                                 Multiplexer([4, 4] * len(neighbours)))
    for k, body in enumerate(neighbours):
        agent = built.agents[body.name]
        follower.link(agent, "pose", mux.get_input_port(2 * k))
        follower.link(agent, "velocity", mux.get_input_port(2 * k + 1))
    select = np.zeros((6 * len(neighbours), 8 * len(neighbours)))
    for k in range(len(neighbours)):
        select[6 * k:6 * k + 3, 8 * k:8 * k + 3] = np.eye(3)
        select[6 * k + 3:6 * k + 6, 8 * k + 4:8 * k + 7] = np.eye(3)
    gain = builder.AddNamedSystem(f"{name}_neighbour_select",
                                  MatrixGain(select))
    builder.Connect(mux.get_output_port(), gain.get_input_port())
    return gain.get_output_port()


def add_mpc_follower(builder, built, follower, leader):
    """Adds the MPC of `follower` (AgentHandles) following `leader` to
    `builder`, the follower's own; what it takes from the leader comes
    through `follower.link` (inputs of the follower's subdiagram)."""
    spec = follower.spec.controller
    name = follower.name  # with the builder's prefix
    noise = built.scenario.noise
    # What both follower MPCs take from the scenario.
    settings = dict(
        desired_bearing=spec.desired_bearing, horizon=spec.horizon,
        period=spec.period, weights=spec.weights, solver=spec.solver,
        params=follower.plant.params,
        jacobian_interval=spec.jacobian_interval,
        clearance=clearance_rows(built.scenario, follower.spec, leader.spec),
        **_given(spec, "bearing_velocity_gain"))
    if follower.spec.kind == "quadrotor":
        if leader.spec.kind == "quadrotor":
            message = _quadrotor_message(builder, name, follower, leader)
        else:
            # The MPC matches the leader's attitude and actuation: a ground
            # leader stands for a level, hovering one.
            message = _level_leader_message(builder, name, follower, leader,
                                            follower.plant.params.hover_thrust)
        size = quadrotor_follower.MESSAGE_SIZE
        mpc = QuadrotorFollowerMpc(**settings, **_given(
            spec, "max_tilt", "disturbance_observer"))
    else:
        message = _unicycle_message(builder, name, follower, leader)
        size = unicycle_follower.MESSAGE_SIZE
        mpc = UnicycleFollowerMpc(**settings, **_given(
            spec, "reverse_desired_bearing", "leader_velocity_filter",
            "leader_velocity_noise", "leader_position_sigma"))
    sigmas = noise.velocity.get(follower.spec.name)
    if sigmas is not None and max(sigmas) > 0:
        message = _add_noise(
            builder, f"{name}_noisy_leader_message", message,
            _white_noise(builder, f"{name}_velocity_noise", list(sigmas),
                         size, noise.period))
    message, link = add_message_faults(builder, built, follower, message,
                                       spec.period)
    mpc = builder.AddNamedSystem(f"{name}_mpc", mpc)
    sensor = builder.AddNamedSystem(
        f"{name}_bearing_sensor",
        BearingSensor(observer=follower.spec.name,
                      neighbors=(leader.spec.name,)))
    builder.Connect(follower.system.GetOutputPort("pose"),
                    sensor.GetInputPort("observer_pose"))
    follower.link(leader, "pose", sensor.GetInputPort("neighbor_pose_0"))
    if noise.bearing > 0:
        builder.Connect(
            _white_noise(builder, f"{name}_bearing_noise",
                         [noise.bearing] * 3, 3, noise.period),
            sensor.GetInputPort("noise"))
    bearing, valid = add_bearing_faults(builder, built, follower,
                                        sensor.get_output_port(), spec.period)
    builder.Connect(bearing, mpc.GetInputPort("bearing"))
    add_mpc_faults(builder, built, follower, mpc, valid, link, spec.period)
    builder.Connect(message, mpc.GetInputPort("leader_message"))
    state_port = "state" if follower.spec.kind == "quadrotor" else "pose"
    builder.Connect(follower.system.GetOutputPort(state_port),
                    mpc.get_input_port(0))
    distance = _add_distance_source(builder, built, follower, leader, spec,
                                    sensor, message)
    builder.Connect(distance, mpc.GetInputPort("distance"))
    if mpc.clearance is not None and mpc.clearance.neighbours:
        builder.Connect(_neighbour_states(builder, built, follower,
                                          mpc.clearance.neighbours),
                        mpc.GetInputPort("neighbour_states"))
    command = mpc.GetOutputPort("command")
    builder.Connect(command, follower.system.GetInputPort(
        "wrench" if follower.spec.kind == "quadrotor" else "command"))
    follower.command_output = command
    built.mpcs[follower.spec.name] = mpc
    return mpc


def _add_distance_source(builder, built, follower, leader, spec, sensor,
                         message):
    name = follower.name
    if spec.distance == "true":
        source = builder.AddNamedSystem(f"{name}_true_distance",
                                        RelativeDistance())
        builder.Connect(follower.system.GetOutputPort("pose"),
                        source.get_input_port(0))
        follower.link(leader, "pose", source.get_input_port(1))
        return source.get_output_port()
    if spec.distance == "nominal":
        source = builder.AddNamedSystem(
            f"{name}_nominal_distance",
            ConstantVectorSource([spec.nominal_distance]))
        return source.get_output_port()
    estimator = builder.AddNamedSystem(
        f"{name}_distance_estimator",
        DistanceEstimator(period=spec.period,
                          initial_distance=spec.nominal_distance,
                          leader_size=message.size()))
    heading = builder.AddNamedSystem(
        f"{name}_heading", MatrixGain(np.array([[0.0, 0.0, 0.0, 1.0]])))
    builder.Connect(follower.system.GetOutputPort("pose"),
                    heading.get_input_port())
    builder.Connect(sensor.get_output_port(), estimator.GetInputPort("bearing"))
    builder.Connect(follower.system.GetOutputPort("velocity"),
                    estimator.GetInputPort("follower_velocity"))
    builder.Connect(heading.get_output_port(),
                    estimator.GetInputPort("follower_heading"))
    builder.Connect(message, estimator.GetInputPort("leader_velocity"))
    built.distance_estimators[follower.spec.name] = estimator
    return estimator.get_output_port()
