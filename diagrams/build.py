"""Scenario (data) -> Drake systems: `add_scenario` adds a scenario's
agents, sensors and controllers to a caller's `DiagramBuilder`; `build`
and `build_diagram` make a Diagram of it alone, with output ports
"{agent}.pose" and "{agent}.state"."""

import dataclasses
import time

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from bearing_formation.diagrams.fault_wiring import plant_faults
from bearing_formation.diagrams.formation import (
    FormationScenario,
    add_formation,
)
from bearing_formation.diagrams.monitor import advance, attitude_monitor
from bearing_formation.diagrams.ports import (
    AgentPorts,
    ScenarioPorts,
    check_free_names,
)
from bearing_formation.diagrams.scenario import (
    DistanceFollowerSpec,
    MpcSpec,
    Scenario,
    TrackingSpec,
)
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
    name: str  # the agent's system name: the builder's prefix + its name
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
    # agent -> {"bearing": BearingFaults, "message": MessageLink}
    fault_systems: dict = dataclasses.field(default_factory=dict)

    def set_initial_conditions(self, context):
        """Writes every agent's initial state from the scenario into the
        root `context` (a new context has them already: they are the
        plants' default states; the MPCs set their own state at
        `Simulator.Initialize()`)."""
        for handles in self.agents.values():
            plant_context = handles.plant.GetMyMutableContextFromRoot(context)
            plant_context.SetContinuousState(initial_state(handles.spec))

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
        simulator.set_monitor(attitude_monitor(self))
        simulator.Initialize()
        start = time.perf_counter()
        if progress is None:
            advance(simulator, duration)
        else:
            steps = max(1, int(np.ceil(duration / 0.5)))
            for k in range(1, steps + 1):
                advance(simulator, min(duration, k * duration / steps))
                progress(context.get_time(), duration,
                         time.perf_counter() - start)
        wall = time.perf_counter() - start
        return Run(self, context, duration, wall, seed)


def initial_state(agent):
    """The plant state of an agent spec at t = 0."""
    if agent.kind == "unicycle":
        return np.array([agent.position[0], agent.position[1],
                         agent.heading])
    x0 = np.zeros(12)
    x0[0:3] = agent.position
    x0[5] = agent.heading
    x0[6:9] = agent.velocity
    return x0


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
        # The fault injectors' counters at the end of the run.
        self.fault_counts = {
            name: {key: system.GetOutputPort("counts").Eval(
                system.GetMyContextFromRoot(context)).copy()
                for key, system in systems.items()}
            for name, systems in built.fault_systems.items()}

    # A run of robots: `formation run --animate` can replay it.
    animatable = True

    def summary(self):
        """The `summary.json` dictionary."""
        from bearing_formation.diagrams.metrics import summarize_agents
        return summarize_agents(self)

    def plot(self, folder):
        """Writes the PNG figures into `folder`; returns their paths."""
        from bearing_formation.diagrams.plots import plot_run
        return plot_run(self, folder)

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


def _add_agent(builder, agent, name, log_period, faults=None):
    make = make_unicycle if agent.kind == "unicycle" else make_quadrotor
    params = UnicycleParams() if agent.kind == "unicycle" \
        else QuadrotorParams()
    system = builder.AddNamedSystem(
        name, make(params, name, initial_state=initial_state(agent),
                   **(faults or {})))
    handles = AgentHandles(spec=agent, name=name, system=system,
                           plant=system.GetSubsystemByName("plant"))
    if log_period is None:
        return handles
    actuator = "wheel_speeds" if agent.kind == "unicycle" \
        else "rotor_speeds_squared"
    for key, port in (("pose", "pose"), ("velocity", "velocity"),
                      ("actuator", actuator)):
        logger = LogVectorOutput(system.GetOutputPort(port), builder,
                                 log_period)
        logger.set_name(f"{name}_{key}_logger")
        handles.loggers[key] = logger
    return handles


def _add_tracking_controller(builder, handles, scenario, references, prefix):
    agent = handles.spec
    reference = reference_for(scenario, agent)
    key = reference.altitude
    if key not in references:
        name = "reference" if not references else f"reference_z{key:g}"
        references[key] = builder.AddNamedSystem(
            prefix + name, ReferenceSource(reference))
    source = references[key]
    system = handles.system
    if agent.kind == "unicycle":
        controller = builder.AddNamedSystem(
            f"{handles.name}_tracking_controller",
            UnicycleTrackingController())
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
            f"{handles.name}_tracking_controller",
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
        f"{handles.name}_distance_controller",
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


def add_scenario(builder, scenario, prefix="", log_period=None):
    """Adds every agent, sensor and controller of `scenario` to `builder`
    (a `DiagramBuilder` the caller owns, which may hold other systems).

    Every system's name starts with `prefix`; a name the builder already
    holds raises a ValueError. With `log_period` [s], loggers record each
    agent's pose, velocity, actuators and command. Returns `ScenarioPorts`:
    per agent (by its scenario name) the `pose` [x, y, z, heading] and
    `state` output ports, and the MPC followers' systems.
    """
    if not isinstance(prefix, str):
        raise ValueError(f"add_scenario: prefix must be a string, got "
                         f"{prefix!r}")
    if log_period is not None and (
            isinstance(log_period, bool) or not isinstance(
                log_period, (int, float)) or not 0 < log_period < np.inf):
        raise ValueError(f"add_scenario: log_period must be positive, got "
                         f"{log_period!r}")
    if isinstance(scenario, FormationScenario):
        return add_formation(builder, scenario, prefix, log_period)
    if not isinstance(scenario, Scenario):
        raise ValueError(f"add_scenario: not a scenario: {scenario!r}")
    check_free_names(builder, [prefix + a.name for a in scenario.agents]
                     + [prefix + "reference"])
    agents = {agent.name: _add_agent(builder, agent, prefix + agent.name,
                                     log_period,
                                     plant_faults(scenario, agent))
              for agent in scenario.agents}
    references = {}
    built = BuiltScenario(scenario=scenario, diagram=None, agents=agents,
                          reference=reference_for(
                              scenario, scenario.reference_agent()))
    for agent in scenario.agents:
        handles = agents[agent.name]
        controller = agent.controller
        if isinstance(controller, TrackingSpec):
            handles.controller = _add_tracking_controller(
                builder, handles, scenario, references, prefix)
        elif isinstance(controller, DistanceFollowerSpec):
            handles.controller = _add_distance_follower(
                builder, handles, agents[controller.leader])
        elif isinstance(controller, MpcSpec):
            from bearing_formation.diagrams.mpc_wiring import add_mpc_follower
            handles.controller = add_mpc_follower(
                builder, built, handles, agents[controller.leader])
        if log_period is not None:
            # What drives the plant: the command its controller sends.
            logger = LogVectorOutput(handles.command_output, builder,
                                     log_period)
            logger.set_name(f"{handles.name}_command_logger")
            handles.loggers["command"] = logger
    return ScenarioPorts(
        agents={name: AgentPorts(pose=h.system.GetOutputPort("pose"),
                                 state=h.system.GetOutputPort("state"))
                for name, h in agents.items()},
        mpcs=dict(built.mpcs), handles=built)


def build(scenario):
    """The scenario alone in one Diagram (named after it) with loggers, via
    `add_scenario`; the diagram exports "{agent}.pose" and "{agent}.state"
    of every agent. Returns a `BuiltScenario` (or a `BuiltFormation` for
    the formation scenarios of Ch. 4): the diagram, its handles and
    `simulate()`."""
    builder = DiagramBuilder()
    ports = add_scenario(builder, scenario, log_period=scenario.log_period)
    for name, agent in ports.agents.items():
        builder.ExportOutput(agent.pose, f"{name}.pose")
        builder.ExportOutput(agent.state, f"{name}.state")
    built = ports.handles
    built.diagram = builder.Build()
    built.diagram.set_name(scenario.name)
    return built


def build_diagram(scenario):
    """The scenario as a built Diagram with output ports "{agent}.pose"
    (x, y, z, heading) and "{agent}.state" (the plant's state) for every
    agent. `Simulator(diagram)`, `Initialize()` and `AdvanceTo(t)` run it
    from the scenario's initial state."""
    return build(scenario).diagram
