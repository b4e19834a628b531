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
from pydrake.geometry import (
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.primitives import LogVectorOutput, Multiplexer

from bearing_formation.diagrams.fault_wiring import plant_faults
from bearing_formation.diagrams.formation import (
    FormationScenario,
    add_formation,
)
from bearing_formation.diagrams.monitor import advance, attitude_monitor
from bearing_formation.diagrams.obstacle_geometry import register_obstacles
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
    """What a caller needs of one agent in the built diagram.

    Each agent is one named subdiagram (its plant chain, sensor,
    controller or MPC, message builders, geometry and loggers), built with
    its own `builder`; while it is built, `system` is the plant chain in
    that builder, afterwards the agent's Diagram in the caller's builder,
    whose outputs are the plant chain's (`pose`, `state`, `velocity`, ...)
    and whose inputs are named after what they carry
    ("uav_leader.pose", "reference.position")."""

    spec: object
    name: str  # the agent's system name: the builder's prefix + its name
    system: object  # the agent's Diagram (the plant chain while building)
    plant: object  # the LeafSystem plant (or MultibodyQuadrotor) inside it
    controller: object = None
    command_output: object = None  # the port that drives the agent
    logger: object = None  # its VectorLogSink (add_scenario's log_period)
    log_rows: dict = None  # AgentLog field -> rows of the logger's vector
    builder: object = None  # the agent's own DiagramBuilder while building
    links: dict = dataclasses.field(default_factory=dict)
    geometry: object = None  # its AgentGeometry (analytic, with a scene)

    @property
    def actuator_limit(self):
        if self.spec.kind == "unicycle":
            return self.plant.params.wheel_speed_limit
        return self.plant.params.max_rotor_speed

    def GetOutputPort(self, name):
        return self.system.GetOutputPort(name)

    def link(self, source, port_name, input_port):
        """Feeds `input_port` (of a system in this agent's builder) from
        `source`'s output `port_name` (another agent's AgentHandles, or a
        system of the caller's builder such as the reference) through an
        input of this agent's subdiagram named "{source}.{port_name}"."""
        label = f"{_short_name(source)}.{port_name}"
        if label in self.links:
            self.builder.ConnectInput(label, input_port)
        else:
            self.builder.ExportInput(input_port, label)
            self.links[label] = (source, port_name)

    def finish(self, builder):
        """Builds the agent's subdiagram into the caller's `builder`."""
        chain = self.system
        for k in range(chain.num_output_ports()):
            port = chain.get_output_port(k)
            self.builder.ExportOutput(port, port.get_name())
        if self.geometry is not None:
            self.builder.ExportOutput(self.geometry.get_output_port(),
                                      "geometry_pose")
        for name in ("body_poses", "body_state"):  # a multibody quadrotor
            if chain.HasInputPort(name):
                self.builder.ExportInput(chain.GetInputPort(name), name)
        diagram = self.builder.Build()
        diagram.set_name(self.name)
        self.system = builder.AddSystem(diagram)
        self.builder = None
        if self.spec.plant == "multibody":
            self.plant.system = self.system  # Finalize wires it to the plant

    def connect_links(self, builder):
        for label, (source, port_name) in self.links.items():
            builder.Connect(source.GetOutputPort(port_name),
                            self.system.GetInputPort(label))


def _short_name(source):
    if isinstance(source, AgentHandles):
        return source.spec.name
    return getattr(source, "link_name", None) or source.get_name()


@dataclasses.dataclass
class BuiltScenario:
    """The diagram of a scenario and the handles into it."""

    scenario: object
    diagram: object
    agents: dict
    reference: UnicycleReference  # the one the tracker or leader follows
    mpcs: dict = dataclasses.field(default_factory=dict)
    distance_estimators: dict = dataclasses.field(default_factory=dict)
    visualizer: object = None  # a MeshcatVisualizer (build(meshcat=...))
    meshcat: object = None
    # agent -> {"bearing": BearingFaults, "message": MessageLink}
    fault_systems: dict = dataclasses.field(default_factory=dict)

    def set_initial_conditions(self, context):
        """Writes every agent's initial state from the scenario into the
        root `context` (a new context has them already: they are the
        plants' default states; the MPCs set their own state at
        `Simulator.Initialize()`)."""
        set_initial_states(self.agents, context)

    def simulate(self, duration=None, seed=None, progress=None,
                 realtime_rate=None, record=False):
        """Runs the scenario from its initial conditions; returns a `Run`.
        `realtime_rate` paces the simulator (1: wall clock); with `record`
        the MeshcatVisualizer records the run (`animation.py` publishes
        it)."""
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
            old = mpc.recorder
            mpc.recorder = StepRecorder(
                keep_problems=old is not None and old.problems is not None,
                detail=old is not None and old.detail)
        if realtime_rate is not None:
            simulator.set_target_realtime_rate(realtime_rate)
        if record:
            if self.visualizer is None:
                raise ValueError("record=True needs build(meshcat=...)")
            self.visualizer.DeleteRecording()
            self.visualizer.StartRecording()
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
        if record:
            self.visualizer.StopRecording()
        return Run(self, context, duration, wall, seed)


def set_initial_states(agents, context):
    """Writes the initial state of every agent (AgentHandles by name) into
    the root `context`."""
    for handles in agents.values():
        x0 = initial_state(handles.spec)
        if handles.spec.plant == "multibody":
            handles.plant.SetState(context, x0)
        else:
            handles.plant.GetMyMutableContextFromRoot(
                context).SetContinuousState(x0)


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
            log = handles.logger.FindLog(context)
            data = log.data()
            rows = {key: data[handles.log_rows[key]].copy()
                    for key in LOGGED_SIGNALS}
            if handles.spec.kind == "quadrotor":
                rows["actuator"] = np.sqrt(np.maximum(rows["actuator"], 0.0))
            self.agents[name] = AgentLog(times=log.sample_times().copy(),
                                         **rows)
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


def _add_agent(builder, agent, name, multibody=None,
               colour=None, faults=None):
    """Adds an agent's plant chain; a multibody quadrotor goes into the
    shared plant of `multibody` (MultibodyQuadrotors). `faults`: keyword
    arguments of the plant chain for the scenario's plant faults."""
    own = DiagramBuilder()
    if agent.kind == "quadrotor" and agent.plant == "multibody":
        if faults:
            raise ValueError(f"{agent.name}: a rotor_efficiency fault needs "
                             "the analytic plant (plant: multibody has none)")
        quadrotor = multibody.AddQuadrotor(name, QuadrotorParams(),
                                           colour=colour, builder=own)
        set_default_state(quadrotor, initial_state(agent))
        handles = AgentHandles(spec=agent, name=name,
                               system=quadrotor.system, plant=quadrotor)
    else:
        make = make_unicycle if agent.kind == "unicycle" else make_quadrotor
        params = UnicycleParams() if agent.kind == "unicycle" \
            else QuadrotorParams()
        system = own.AddNamedSystem(
            "plant_chain", make(params, name,
                                initial_state=initial_state(agent),
                                **(faults or {})))
        handles = AgentHandles(spec=agent, name=name, system=system,
                               plant=system.GetSubsystemByName("plant"))
    handles.builder = own
    return handles


#: What an agent's logger records, in order (the `AgentLog` fields).
LOGGED_SIGNALS = ("pose", "velocity", "actuator", "command")


def _add_logger(handles, log_period):
    """One `VectorLogSink` per agent, of its pose, velocity, actuators and
    command stacked by a `Multiplexer` (each logger's periodic event costs
    Drake's dispatch about 4 us a step: one logger instead of four saves
    5 % of the team's run)."""
    chain = handles.system
    actuator = "wheel_speeds" if handles.spec.kind == "unicycle" \
        else "rotor_speeds_squared"
    ports = [chain.GetOutputPort("pose"), chain.GetOutputPort("velocity"),
             chain.GetOutputPort(actuator), handles.command_output]
    builder = handles.builder
    mux = builder.AddNamedSystem(f"{handles.name}_logged_signals",
                                 Multiplexer([p.size() for p in ports]))
    for k, port in enumerate(ports):
        builder.Connect(port, mux.get_input_port(k))
    logger = LogVectorOutput(mux.get_output_port(), builder, log_period)
    logger.set_name(f"{handles.name}_logger")
    handles.logger = logger
    handles.log_rows = {}
    row = 0
    for key, port in zip(LOGGED_SIGNALS, ports):
        handles.log_rows[key] = slice(row, row + port.size())
        row += port.size()


def set_default_state(quadrotor, x):
    """A multibody quadrotor's default pose from its 12-state `x` (a new
    context starts there). A MultibodyPlant has no default velocity: a
    nonzero initial velocity is set in a context by `ScenarioPorts.
    set_initial_state` (BuiltScenario.simulate does)."""
    quadrotor.joint.SetDefaultPose(RigidTransform(
        RollPitchYaw(x[3:6]), x[0:3]))


def _add_multibody(builder, scenario, prefix, plant, scene_graph):
    """The MultibodyQuadrotors of the scenario's multibody agents: in the
    caller's `plant` (not finalized), or a new continuous plant named
    '{prefix}multibody_plant', registered with `scene_graph` if any."""
    if not any(a.plant == "multibody" for a in scenario.agents):
        if plant is not None:
            raise ValueError("add_scenario: plant= given but no agent is "
                             "'plant: multibody'")
        return None
    from bearing_formation.systems.multibody_quadrotor import (
        MultibodyQuadrotors,
    )
    if plant is None:
        plant = builder.AddNamedSystem(f"{prefix}multibody_plant",
                                       MultibodyPlant(0.0))
        if scene_graph is not None:
            plant.RegisterAsSourceForSceneGraph(scene_graph)
            builder.Connect(plant.get_geometry_pose_output_port(),
                            scene_graph.get_source_pose_port(
                                plant.get_source_id()))
            builder.Connect(scene_graph.get_query_output_port(),
                            plant.get_geometry_query_input_port())
    return MultibodyQuadrotors(builder, plant)


def _scene_graph(builder, scene_graph, prefix):
    """None, the caller's SceneGraph, or (True) a new one."""
    if scene_graph is None or scene_graph is False:
        return None
    if scene_graph is True:
        return builder.AddNamedSystem(f"{prefix}scene_graph", SceneGraph())
    if not isinstance(scene_graph, SceneGraph):
        raise ValueError(f"add_scenario: scene_graph must be a SceneGraph, "
                         f"True or None, got {scene_graph!r}")
    return scene_graph


def _add_tracking_controller(builder, handles, scenario, references, prefix):
    agent = handles.spec
    reference = reference_for(scenario, agent)
    key = reference.altitude
    if key not in references:
        name = "reference" if not references else f"reference_z{key:g}"
        references[key] = builder.AddNamedSystem(
            prefix + name, ReferenceSource(reference))
        references[key].link_name = name  # the agents' input names
    source = references[key]
    system = handles.system
    builder = handles.builder
    if agent.kind == "unicycle":
        controller = builder.AddNamedSystem(
            f"{handles.name}_tracking_controller",
            UnicycleTrackingController())
        builder.Connect(system.GetOutputPort("state"),
                        controller.GetInputPort("state"))
        handles.link(source, "pose", controller.GetInputPort(
            "reference_pose"))
        handles.link(source, "speed_commands", controller.GetInputPort(
            "reference_speed_commands"))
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
            handles.link(source, signal,
                         controller.GetInputPort(f"reference_{signal}"))
        command = controller.get_output_port()
        builder.Connect(command, system.GetInputPort("wrench"))
    handles.command_output = command
    return controller


def _add_distance_follower(handles, leader_handles):
    spec = handles.spec.controller
    builder = handles.builder
    controller = builder.AddNamedSystem(
        f"{handles.name}_distance_controller",
        DistanceFollowerController(DistanceFollowerGains(
            desired_distance=spec.desired_distance,
            desired_angle=spec.desired_angle, gain=spec.gain)))
    builder.Connect(handles.system.GetOutputPort("pose"),
                    controller.GetInputPort("follower_pose"))
    handles.link(leader_handles, "pose", controller.GetInputPort(
        "leader_pose"))
    handles.link(leader_handles, "velocity", controller.GetInputPort(
        "leader_velocity"))
    handles.command_output = controller.get_output_port()
    builder.Connect(handles.command_output,
                    handles.system.GetInputPort("command"))
    return controller


def add_scenario(builder, scenario, prefix="", log_period=None,
                 scene_graph=None, plant=None):
    """Adds every agent, sensor and controller of `scenario` to `builder`
    (a `DiagramBuilder` the caller owns, which may hold other systems).

    Every system's name starts with `prefix`; a name the builder already
    holds raises a ValueError. With `log_period` [s], loggers record each
    agent's pose, velocity, actuators and command. With `scene_graph` (the
    caller's `SceneGraph`, or True for a new one named
    '{prefix}scene_graph') every agent's geometry is registered with it and
    posed every step: the analytic agents through `AgentGeometry`, the
    multibody quadrotors (``plant: multibody``) through their plant. Those
    share one `MultibodyPlant`: `plant` (the caller's, not yet finalized;
    add_scenario finalizes it) or a new continuous one. Returns
    `ScenarioPorts`: per agent (by its scenario name) the `pose`
    [x, y, z, heading] and `state` output ports, the MPC followers'
    systems and the scene graph.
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
        if scene_graph is not None or plant is not None:
            raise ValueError("add_scenario: the kinematic formations of "
                             "Ch. 4 have no geometry or plant")
        return add_formation(builder, scenario, prefix, log_period)
    if not isinstance(scenario, Scenario):
        raise ValueError(f"add_scenario: not a scenario: {scenario!r}")
    roots = [a.name for a in scenario.agents] + ["reference"]
    if scene_graph is True:
        roots.append("scene_graph")
    if plant is None and any(a.plant == "multibody"
                             for a in scenario.agents):
        roots += ["multibody_plant", "quadrotor_spatial_forces"]
    check_free_names(builder, [prefix + root for root in roots])
    if plant is not None and (not isinstance(plant, MultibodyPlant)
                              or plant.is_finalized()):
        raise ValueError(f"add_scenario: plant must be a MultibodyPlant "
                         f"not yet finalized, got {plant!r}")
    scene_graph = _scene_graph(builder, scene_graph, prefix)
    if plant is not None and scene_graph is None and \
            plant.geometry_source_is_registered():
        raise ValueError("add_scenario: plant= is registered with a "
                         "SceneGraph: pass it as scene_graph= too")
    multibody = _add_multibody(builder, scenario, prefix, plant, scene_graph)
    agents = {agent.name: _add_agent(builder, agent, prefix + agent.name,
                                     multibody, agent_colour(k),
                                     plant_faults(scenario, agent))
              for k, agent in enumerate(scenario.agents)}
    if scene_graph is not None:
        _add_geometry(scene_graph, agents)
        register_obstacles(scene_graph, scenario.obstacles,
                           f"{prefix}obstacles")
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
                handles, agents[controller.leader])
        elif isinstance(controller, MpcSpec):
            from bearing_formation.diagrams.mpc_wiring import add_mpc_follower
            handles.controller = add_mpc_follower(
                handles.builder, built, handles, agents[controller.leader])
        if log_period is not None:
            _add_logger(handles, log_period)
    # One subdiagram per agent, then the links between them.
    for handles in agents.values():
        handles.finish(builder)
    for handles in agents.values():
        handles.connect_links(builder)
        if handles.geometry is not None:
            builder.Connect(handles.system.GetOutputPort("geometry_pose"),
                            scene_graph.get_source_pose_port(
                                handles.geometry.source_id))
    if multibody is not None:
        multibody.Finalize()
        multibody.multiplexer.set_name(f"{prefix}quadrotor_spatial_forces")
    return ScenarioPorts(
        agents={name: AgentPorts(pose=h.system.GetOutputPort("pose"),
                                 state=h.system.GetOutputPort("state"))
                for name, h in agents.items()},
        mpcs=dict(built.mpcs), handles=built, scene_graph=scene_graph,
        multibody_plant=None if multibody is None else multibody.plant)


def agent_colour(k):
    """The colour of the k-th agent, in the geometry and the plots."""
    from bearing_formation.diagrams.animation import COLOURS
    return COLOURS[k % len(COLOURS)]


def _add_geometry(scene_graph, agents):
    """Each analytic agent's AgentGeometry, in the agent's subdiagram (the
    multibody ones registered theirs on their bodies)."""
    from bearing_formation.systems.geometry import AgentGeometry
    for k, handles in enumerate(agents.values()):
        if handles.spec.plant != "multibody":
            geometry = handles.builder.AddSystem(AgentGeometry(
                scene_graph, handles.name, handles.spec.kind,
                handles.plant.params, agent_colour(k)))
            handles.builder.Connect(handles.system.GetOutputPort("state"),
                                    geometry.get_input_port())
            handles.geometry = geometry


def build(scenario, meshcat=None, publish_period=None):
    """The scenario alone in one Diagram (named after it) with loggers, via
    `add_scenario`; the diagram exports "{agent}.pose" and "{agent}.state"
    of every agent. With `meshcat` (a `pydrake.geometry.Meshcat`) the
    agents' geometry goes into a SceneGraph drawn by a MeshcatVisualizer
    (every `publish_period` s, default 0.04 s; `BuiltScenario.visualizer`).
    Returns a `BuiltScenario` (or a `BuiltFormation` for the formation
    scenarios of Ch. 4): the diagram, its handles and `simulate()`."""
    builder = DiagramBuilder()
    ports = add_scenario(builder, scenario, log_period=scenario.log_period,
                         scene_graph=meshcat is not None or None)
    for name, agent in ports.agents.items():
        builder.ExportOutput(agent.pose, f"{name}.pose")
        builder.ExportOutput(agent.state, f"{name}.state")
    built = ports.handles
    if meshcat is not None:
        params = MeshcatVisualizerParams()
        # A multiple of the scenarios' 1-ms steps: drawing does not split
        # an integration step, so the run is the one without Meshcat.
        params.publish_period = publish_period or 0.04
        built.visualizer = MeshcatVisualizer.AddToBuilder(
            builder, ports.scene_graph, meshcat, params)
        built.meshcat = meshcat
    built.diagram = builder.Build()
    built.diagram.set_name(scenario.name)
    return built


def build_diagram(scenario):
    """The scenario as a built Diagram with output ports "{agent}.pose"
    (x, y, z, heading) and "{agent}.state" (the plant's state) for every
    agent. `Simulator(diagram)`, `Initialize()` and `AdvanceTo(t)` run it
    from the scenario's initial state."""
    return build(scenario).diagram
