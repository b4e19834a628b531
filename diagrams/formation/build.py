"""A formation scenario of Ch. 4 -> systems in a Drake diagram, and its
simulation."""

import dataclasses
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.primitives import (
    Demultiplexer,
    Integrator,
    LogVectorOutput,
    MatrixGain,
    Multiplexer,
)

from bearing_formation.diagrams.formation.scenario import FormationScenario
from bearing_formation.diagrams.ports import (
    AgentPorts,
    ScenarioPorts,
    check_free_names,
)
from bearing_formation.systems.formation_control import (
    BearingFormationController,
    BearingYawFormationController,
    YawKinematicsPlant,
)
from bearing_formation.systems.rigidity import (
    bearing_vectors,
    heading_bearings,
)


def agent_name(i):
    return f"agent_{i}"


def _width(s):
    return 4 if s.law == "yaw" else s.dimension


class FormationRun:
    def __init__(self, scenario, times, positions, headings, wall_time, seed):
        self.scenario = scenario
        self.times = times
        self.positions = positions  # (n, d, samples)
        self.headings = headings  # (n, samples) or None
        self.wall_time = wall_time
        self.seed = seed
        self.duration = float(times[-1])

    def bearing_errors(self):
        """(m, samples) ||g*_k - g_k(t)|| of every edge."""
        s = self.scenario
        g_star = s.desired_bearings()
        errors = []
        for k in range(self.times.size):
            p = self.positions[:, :, k]
            if s.law == "yaw":
                g = heading_bearings(p, self.headings[:, k], s.edges)
            else:
                g = bearing_vectors(p, s.edges)
            errors.append(np.linalg.norm(g_star - g, axis=1))
        return np.array(errors).T


    def summary(self):
        from bearing_formation.diagrams.formation.summary import (
            summarize_formation,
        )
        return summarize_formation(self)

    def plot(self, folder):
        from bearing_formation.diagrams.formation.plots import plot_formation
        return plot_formation(self, folder)

    # Kinematic points and model-4.6 agents have no bodies to replay.
    animatable = False


@dataclasses.dataclass
class BuiltFormation:
    """The diagram of a formation scenario and the handles into it."""

    scenario: FormationScenario
    diagram: object
    plants: list
    logger: object
    controller: object

    def simulate(self, duration=None, seed=None, progress=None):
        """Runs the formation from its initial positions (the plants'
        default states); returns a `FormationRun`."""
        s = self.scenario
        duration = s.duration if duration is None else duration
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be positive, got {duration!r}")
        simulator = Simulator(self.diagram)
        context = simulator.get_mutable_context()
        simulator.Initialize()
        start = time.perf_counter()
        simulator.AdvanceTo(duration)
        if progress:
            progress(duration, duration, time.perf_counter() - start)
        wall = time.perf_counter() - start
        log = self.logger.FindLog(context)
        width = _width(s)
        stacked = log.data().reshape(s.n, width, -1)
        headings = stacked[:, 3, :] if s.law == "yaw" else None
        return FormationRun(s, log.sample_times().copy(),
                            stacked[:, :3 if s.law == "yaw" else width, :],
                            headings, wall, seed)


def initial_state(s, i):
    """Agent i's initial state: its position (and heading, yaw law)."""
    x0 = np.asarray(s.initial[i], dtype=float)
    if s.law == "yaw":
        x0 = np.append(x0, s.initial_headings[i] if s.initial_headings
                       else 0.0)
    return x0


def add_formation(builder, s, prefix="", log_period=None):
    """Adds the agents and the formation controller of `s` to `builder`
    (names start with `prefix`); returns `ScenarioPorts` whose handles are
    a `BuiltFormation` without its diagram. With `log_period` a logger
    records every agent's pose."""
    check_free_names(builder, [prefix + agent_name(i) for i in range(s.n)]
                     + [prefix + "team", prefix + "formation_controller"])
    d, width = s.dimension, _width(s)
    mux = builder.AddNamedSystem(f"{prefix}team_poses",
                                 Multiplexer([width] * s.n))
    demux = builder.AddNamedSystem(f"{prefix}team_commands",
                                   Demultiplexer(s.n * width, width))
    if s.law == "yaw":
        controller = BearingYawFormationController(
            s.n, s.edges, s.desired_bearings(), s.gain)
    else:
        controller = BearingFormationController(
            s.n, d, s.edges, s.desired_bearings(), s.law, s.leaders,
            s.leader_velocity_at, s.gain, s.integral_gain)
    controller = builder.AddNamedSystem(f"{prefix}formation_controller",
                                        controller)
    # A point's pose is [p, 0 (z in 2-D), heading 0].
    to_pose = np.zeros((4, d))
    to_pose[:d, :d] = np.eye(d)
    plants, agents = [], {}
    for i in range(s.n):
        name = agent_name(i)
        if s.law == "yaw":
            plant = YawKinematicsPlant(initial_state(s, i))
        else:
            plant = Integrator(d)
            plant.set_default_integral_value(initial_state(s, i))
        plant = builder.AddNamedSystem(prefix + name, plant)
        builder.Connect(demux.get_output_port(i), plant.get_input_port(0))
        builder.Connect(plant.get_output_port(0), mux.get_input_port(i))
        pose = plant.get_output_port(0)
        if s.law != "yaw":
            gain = builder.AddNamedSystem(f"{prefix}{name}_pose",
                                          MatrixGain(to_pose))
            builder.Connect(pose, gain.get_input_port())
            pose = gain.get_output_port()
        agents[name] = AgentPorts(pose=pose, state=plant.get_output_port(0))
        plants.append(plant)
    builder.Connect(mux.get_output_port(), controller.get_input_port(0))
    builder.Connect(controller.get_output_port(0), demux.get_input_port(0))
    logger = None
    if log_period is not None:
        logger = LogVectorOutput(mux.get_output_port(), builder, log_period)
        logger.set_name(f"{prefix}team_logger")
    return ScenarioPorts(agents=agents, handles=BuiltFormation(
        s, None, plants, logger, controller))
