"""Scenario (data) -> one Drake Diagram with named systems and loggers."""

import dataclasses
import time

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from bearing_formation.diagrams.scenario import DistanceFollowerSpec, MpcSpec, TrackingSpec
from bearing_formation.systems.mpc.follower import StepRecorder
from bearing_formation.systems.distance_follower import (
    DistanceFollowerController,
    DistanceFollowerGains,
)
from bearing_formation.systems.quadrotor import QuadrotorParams, make_quadrotor
from bearing_formation.systems.reference import ReferenceSource, UnicycleReference
from bearing_formation.systems.tracking import (
    UnicycleTrackingController,
    make_quadrotor_tracking_controller,
)
from bearing_formation.systems.unicycle import UnicycleParams, make_unicycle


@dataclasses.dataclass
class AgentHandles:
    """What a caller needs of one agent in the built diagram."""

    spec: object
    system: object  # the agent's Diagram (plant + actuator chain)
    plant: object  # the LeafSystem plant inside it
    controller: object = None
    command_output: object = None  # the port that drives the agent
    loggers: dict = dataclasses.field(default_factory=dict)

    @property
    def actuator_limit(self):
        if self.spec.kind == "unicycle":
            return self.plant.params.wheel_speed_limit
        return self.plant.params.max_rotor_speed


@dataclasses.dataclass
class BuiltScenario:
    """The diagram of a scenario and the handles into it."""

    scenario: object
    diagram: object
    agents: dict
    reference: UnicycleReference  # the one the tracker or leader follows
    mpcs: dict = dataclasses.field(default_factory=dict)
    distance_estimators: dict = dataclasses.field(default_factory=dict)

    def set_initial_conditions(self, context):
        """Writes every agent's initial state from the scenario into the
        root `context`."""
        for handles in self.agents.values():
            spec = handles.spec
            plant_context = handles.plant.GetMyMutableContextFromRoot(context)
            if spec.kind == "unicycle":
                x0 = [spec.position[0], spec.position[1], spec.heading]
            else:
                x0 = np.zeros(12)
                x0[0:3] = spec.position
                x0[5] = spec.heading
                x0[6:9] = spec.velocity
            plant_context.SetContinuousState(x0)

    def simulate(self, duration=None, seed=None, progress=None):
        """Runs the scenario from its initial conditions; returns a `Run`."""
        duration = self.scenario.duration if duration is None else duration
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be positive, got {duration!r}")
        simulator = Simulator(self.diagram)
        ApplySimulatorConfig(self.scenario.simulator.config(), simulator)
        context = simulator.get_mutable_context()
        # Random sources draw from the context: seed before the initial
        # state is set, so that the same seed gives the same run.
        self.diagram.SetRandomContext(
            context, RandomGenerator(0 if seed is None else int(seed)))
        self.set_initial_conditions(context)
        for mpc in self.mpcs.values():  # this run's step times
            keep = mpc.recorder is not None and \
                mpc.recorder.problems is not None
            mpc.recorder = StepRecorder(keep_problems=keep)
        simulator.Initialize()
        start = time.perf_counter()
        if progress is None:
            simulator.AdvanceTo(duration)
        else:
            steps = max(1, int(np.ceil(duration / 0.5)))
            for k in range(1, steps + 1):
                simulator.AdvanceTo(min(duration, k * duration / steps))
                progress(context.get_time(), duration,
                         time.perf_counter() - start)
        wall = time.perf_counter() - start
        return Run(self, context, duration, wall, seed)


@dataclasses.dataclass
class AgentLog:
    """Logged signals of one agent, sampled at the scenario's log period."""

    times: np.ndarray
    pose: np.ndarray  # (4, n): x, y, z, heading
    velocity: np.ndarray  # (4, n): world velocity, heading rate
    actuator: np.ndarray  # (k, n): wheel speeds or rotor speeds [rad/s]
    command: np.ndarray  # (m, n): [v, w] or [tau_x, tau_y, tau_z, T]


class Run:
    """The outcome of one simulation: logs as arrays and the MPC counters."""

    def __init__(self, built, context, duration, wall_time, seed):
        self.built = built
        self.scenario = built.scenario
        self.duration = duration
        self.wall_time = wall_time
        self.seed = seed
        self.agents = {}
        for name, handles in built.agents.items():
            logs = {key: logger.FindLog(context)
                    for key, logger in handles.loggers.items()}
            actuator = logs["actuator"].data()
            if handles.spec.kind == "quadrotor":
                actuator = np.sqrt(np.maximum(actuator, 0.0))
            self.agents[name] = AgentLog(
                times=logs["pose"].sample_times().copy(),
                pose=logs["pose"].data().copy(),
                velocity=logs["velocity"].data().copy(),
                actuator=actuator.copy(),
                command=logs["command"].data().copy())
        self.mpc_stats = {
            name: mpc.statistics(mpc.GetMyContextFromRoot(context))
            for name, mpc in built.mpcs.items()}

    def reference_positions(self, name):
        """The reference positions (3, n) at the agent's log times."""
        log = self.agents[name]
        reference = reference_for(self.scenario, self.scenario.agent(name))
        return np.array([reference.evaluate(t)[0] for t in log.times]).T


def reference_for(scenario, agent):
    """The UnicycleReference an agent of this kind would track."""
    spec = scenario.reference
    altitude = spec.altitude if agent.kind == "quadrotor" else 0.0
    return UnicycleReference(speed=spec.speed, turn_rates=spec.turn_rates,
                             start=spec.start, altitude=altitude)


def _add_agent(builder, agent, scenario):
    if agent.kind == "unicycle":
        params = UnicycleParams()
        system = builder.AddNamedSystem(agent.name,
                                        make_unicycle(params, agent.name))
        actuator = "wheel_speeds"
    else:
        params = QuadrotorParams()
        system = builder.AddNamedSystem(agent.name,
                                        make_quadrotor(params, agent.name))
        actuator = "rotor_speeds_squared"
    handles = AgentHandles(spec=agent, system=system,
                           plant=system.GetSubsystemByName("plant"))
    period = scenario.log_period
    for key, port in (("pose", "pose"), ("velocity", "velocity"),
                      ("actuator", actuator)):
        logger = LogVectorOutput(system.GetOutputPort(port), builder, period)
        logger.set_name(f"{agent.name}_{key}_logger")
        handles.loggers[key] = logger
    return handles


def _add_tracking_controller(builder, handles, scenario, references):
    agent = handles.spec
    reference = reference_for(scenario, agent)
    key = reference.altitude
    if key not in references:
        name = "reference" if not references else f"reference_z{key:g}"
        references[key] = builder.AddNamedSystem(
            name, ReferenceSource(reference))
    source = references[key]
    system = handles.system
    if agent.kind == "unicycle":
        controller = builder.AddNamedSystem(
            f"{agent.name}_tracking_controller", UnicycleTrackingController())
        builder.Connect(system.GetOutputPort("state"),
                        controller.GetInputPort("state"))
        builder.Connect(source.GetOutputPort("pose"),
                        controller.GetInputPort("reference_pose"))
        builder.Connect(source.GetOutputPort("speed_commands"),
                        controller.GetInputPort("reference_speed_commands"))
        command = controller.get_output_port()
        builder.Connect(command, system.GetInputPort("command"))
    else:
        controller = builder.AddNamedSystem(
            f"{agent.name}_tracking_controller",
            make_quadrotor_tracking_controller(
                handles.plant.params, desired_yaw=0.0))
        builder.Connect(system.GetOutputPort("state"),
                        controller.GetInputPort("state"))
        for signal in ("position", "velocity", "acceleration"):
            builder.Connect(source.GetOutputPort(signal),
                            controller.GetInputPort(f"reference_{signal}"))
        command = controller.get_output_port()
        builder.Connect(command, system.GetInputPort("wrench"))
    handles.command_output = command
    return controller


def _add_distance_follower(builder, handles, leader_handles):
    spec = handles.spec.controller
    controller = builder.AddNamedSystem(
        f"{handles.spec.name}_distance_controller",
        DistanceFollowerController(DistanceFollowerGains(
            desired_distance=spec.desired_distance,
            desired_angle=spec.desired_angle, gain=spec.gain)))
    builder.Connect(handles.system.GetOutputPort("pose"),
                    controller.GetInputPort("follower_pose"))
    builder.Connect(leader_handles.system.GetOutputPort("pose"),
                    controller.GetInputPort("leader_pose"))
    builder.Connect(leader_handles.system.GetOutputPort("velocity"),
                    controller.GetInputPort("leader_velocity"))
    handles.command_output = controller.get_output_port()
    builder.Connect(handles.command_output,
                    handles.system.GetInputPort("command"))
    return controller


def build(scenario):
    """Builds the scenario's diagram; returns a `BuiltScenario` (or a
    `BuiltFormation` for the formation scenarios of Ch. 4)."""
    from bearing_formation.diagrams.formation import FormationScenario, build_formation
    if isinstance(scenario, FormationScenario):
        return build_formation(scenario)
    builder = DiagramBuilder()
    agents = {agent.name: _add_agent(builder, agent, scenario)
              for agent in scenario.agents}
    references = {}
    built = BuiltScenario(scenario=scenario, diagram=None, agents=agents,
                          reference=None)
    for agent in scenario.agents:
        handles = agents[agent.name]
        controller = agent.controller
        if isinstance(controller, TrackingSpec):
            handles.controller = _add_tracking_controller(
                builder, handles, scenario, references)
        elif isinstance(controller, DistanceFollowerSpec):
            handles.controller = _add_distance_follower(
                builder, handles, agents[controller.leader])
        elif isinstance(controller, MpcSpec):
            from bearing_formation.diagrams.mpc_wiring import add_mpc_follower
            handles.controller = add_mpc_follower(
                builder, built, handles, agents[controller.leader])
    for handles in agents.values():
        # What drives the plant: the command its controller sends.
        logger = LogVectorOutput(handles.command_output, builder,
                                 scenario.log_period)
        logger.set_name(f"{handles.spec.name}_command_logger")
        handles.loggers["command"] = logger
    diagram = builder.Build()
    diagram.set_name(scenario.name)
    built.diagram = diagram
    built.reference = reference_for(
        scenario, next(a for a in scenario.agents if a.role != "follower"))
    return built
