"""Bearing-only formation scenarios of Ch. 4: teams of single integrators
(Eq. 4.5, 4.24, 4.26) or yawing quadrotors on the simplified model 4.6
(Eq. 4.13-4.14), as data, diagram, summary and plots."""

import dataclasses
import itertools
import os
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    Demultiplexer,
    Integrator,
    LogVectorOutput,
    Multiplexer,
)

from bearing_formation.systems.formation_control import (
    BearingFormationController,
    BearingYawFormationController,
    YawKinematicsPlant,
)
from bearing_formation.systems.rigidity import (
    bearing_vectors,
    check_edges,
    check_positions,
    heading_bearings,
    target_formation,
)


@dataclasses.dataclass(frozen=True)
class FormationScenario:
    """A bearing-only formation: the target configuration defines the
    desired bearings g*_ij of the edges; agents start at `initial`.

    ``law``: leaderless, proportional, proportional-integral (single
    integrators) or yaw (model 4.6). ``leader_velocity`` is
    ((start time, velocity), ...), piecewise constant."""

    name: str
    description: str
    target: tuple  # (n, d) target positions
    edges: tuple
    initial: tuple  # (n, d) initial positions
    law: str
    leaders: tuple = ()
    leader_velocity: tuple = ()
    target_headings: tuple = ()  # yaw law: desired yaw of each agent
    initial_headings: tuple = ()
    gain: float = 1.0
    integral_gain: float = 0.5
    duration: float = 30.0
    log_period: float = 0.01

    def __post_init__(self):
        target = check_positions(self.target)
        n, d = target.shape
        check_positions(self.initial, d)
        if len(self.initial) != n:
            raise ValueError(f"initial has {len(self.initial)} agents, "
                             f"target {n}")
        check_edges(n, self.edges)
        if self.law == "yaw" and d != 3:
            raise ValueError("the yaw law works in 3-D")

    @property
    def n(self):
        return len(self.target)

    @property
    def dimension(self):
        return len(self.target[0])

    def desired_bearings(self):
        if self.law == "yaw":
            return heading_bearings(self.target, self.target_headings,
                                    self.edges)
        return bearing_vectors(self.target, self.edges)

    def leader_velocity_at(self, t):
        velocity = np.zeros(self.dimension)
        for start, value in self.leader_velocity:
            if t >= start:
                velocity = np.asarray(value, dtype=float)
        return velocity

    def target_at(self, t):
        """Target positions (n, d) at time t: leaders where they are
        driven, followers at p_f* = -B_ff^-1 B_fl p_l (Eq. 4.21)."""
        if not self.leaders:
            return None
        p_l = np.array([self.leader_position(i, t) for i in self.leaders])
        result = target_formation(self.desired_bearings(), self.edges,
                                  self.leaders, p_l, self.n)
        if not result["unique"]:
            raise ValueError(f"{self.name}: the target formation is not "
                             "unique (B_ff is singular)")
        target = np.zeros((self.n, self.dimension))
        target[list(self.leaders)] = p_l
        target[result["followers"]] = result["follower_positions"]
        return target

    def leader_position(self, i, t):
        """Exact position of leader i at time t (piecewise-constant v)."""
        p = np.asarray(self.initial[i], dtype=float).copy()
        segments = list(self.leader_velocity) + [(np.inf, None)]
        for (start, value), (end, _) in zip(segments, segments[1:]):
            if t > start:
                p += np.asarray(value) * (min(t, end) - start)
        return p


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


@dataclasses.dataclass
class BuiltFormation:
    scenario: FormationScenario
    diagram: object
    plants: list
    logger: object
    controller: object

    def simulate(self, duration=None, seed=None, progress=None):
        s = self.scenario
        duration = s.duration if duration is None else duration
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be positive, got {duration!r}")
        simulator = Simulator(self.diagram)
        context = simulator.get_mutable_context()
        for i, plant in enumerate(self.plants):
            x0 = np.asarray(s.initial[i], dtype=float)
            if s.law == "yaw":
                heading = s.initial_headings[i] if s.initial_headings else 0.0
                x0 = np.append(x0, heading)
            plant.GetMyMutableContextFromRoot(context).SetContinuousState(x0)
        start = time.perf_counter()
        simulator.AdvanceTo(duration)
        if progress:
            progress(duration, duration, time.perf_counter() - start)
        wall = time.perf_counter() - start
        log = self.logger.FindLog(context)
        data = log.data()
        width = 4 if s.law == "yaw" else s.dimension
        stacked = data.reshape(s.n, width, -1)
        headings = stacked[:, 3, :] if s.law == "yaw" else None
        return FormationRun(s, log.sample_times().copy(),
                            stacked[:, :3 if s.law == "yaw" else width, :],
                            headings, wall, seed)


def build_formation(s):
    builder = DiagramBuilder()
    d = s.dimension
    width = 4 if s.law == "yaw" else d
    mux = builder.AddNamedSystem("team_poses", Multiplexer([width] * s.n))
    demux = builder.AddNamedSystem("team_commands",
                                   Demultiplexer(s.n * width, width))
    if s.law == "yaw":
        controller = BearingYawFormationController(
            s.n, s.edges, s.desired_bearings(), s.gain)
    else:
        controller = BearingFormationController(
            s.n, d, s.edges, s.desired_bearings(), s.law, s.leaders,
            s.leader_velocity_at, s.gain, s.integral_gain)
    controller = builder.AddNamedSystem("formation_controller", controller)
    plants = []
    for i in range(s.n):
        name = f"agent_{i}"
        plant = builder.AddNamedSystem(
            name, YawKinematicsPlant() if s.law == "yaw" else Integrator(d))
        builder.Connect(demux.get_output_port(i), plant.get_input_port(0))
        builder.Connect(plant.get_output_port(0), mux.get_input_port(i))
        plants.append(plant)
    builder.Connect(mux.get_output_port(), controller.get_input_port(0))
    builder.Connect(controller.get_output_port(0), demux.get_input_port(0))
    logger = LogVectorOutput(mux.get_output_port(), builder, s.log_period)
    logger.set_name("team_logger")
    diagram = builder.Build()
    diagram.set_name(s.name)
    return BuiltFormation(s, diagram, plants, logger, controller)


def summarize_formation(run):
    s = run.scenario
    errors = run.bearing_errors()
    after = run.times >= min(20.0, 0.4 * run.duration)
    summary = {
        "scenario": s.name, "duration_s": run.duration,
        "wall_time_s": float(run.wall_time),
        "seed": None if run.seed is None else int(run.seed),
        "agents": {}, "edges": [], "mpc": {},
    }
    kind = "quadrotor" if s.law == "yaw" else "point"
    for i in range(s.n):
        p = run.positions[i]
        speed = np.linalg.norm(np.diff(p, axis=1), axis=0) / np.diff(
            run.times)
        entry = {"kind": kind,
                 "role": "leader" if i in s.leaders else "follower",
                 "final_position": [float(v) for v in p[:, -1]],
                 "max_speed_mps": float(speed.max())}
        if s.law == "yaw":
            entry["max_abs_yaw_rad"] = float(np.max(np.abs(run.headings[i])))
        summary["agents"][f"agent_{i}"] = entry
    for k, (i, j) in enumerate(np.asarray(s.edges)):
        distance = np.linalg.norm(run.positions[j] - run.positions[i], axis=0)
        summary["edges"].append({
            "from": f"agent_{i}", "to": f"agent_{j}",
            "bearing_error": {"final": float(errors[k, -1]),
                              "max_after_20s": float(errors[k, after].max())},
            "distance_m": {"final": float(distance[-1]),
                           "min": float(distance.min())}})
    p0, p1 = run.positions[:, :, 0], run.positions[:, :, -1]
    formation = {}
    if s.law == "leaderless":
        c0, c1 = p0.mean(axis=0), p1.mean(axis=0)
        formation["centroid_drift_m"] = float(np.linalg.norm(c1 - c0))
        scale = [np.sqrt(np.mean(np.sum((p - p.mean(axis=0))**2, axis=1)))
                 for p in (p0, p1)]
        formation["scale_initial_m"] = float(scale[0])
        formation["scale_final_m"] = float(scale[1])
    if s.leaders:
        target = s.target_at(run.times[-1])
        formation["target_error_m"] = float(
            np.max(np.linalg.norm(p1 - target, axis=1)))
    summary["formation"] = formation
    summary["min_separation_m"] = float(min(
        np.min(np.linalg.norm(run.positions[i] - run.positions[j], axis=0))
        for i, j in itertools.combinations(range(s.n), 2)))
    return summary


def plot_formation(run, folder):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(folder, exist_ok=True)
    s = run.scenario
    fig = plt.figure(figsize=(7, 6))
    three_d = s.dimension == 3
    ax = fig.add_subplot(111, projection="3d" if three_d else None)
    for i in range(s.n):
        p = run.positions[i]
        line, = ax.plot(*p, label=f"agent_{i}" +
                        (" (leader)" if i in s.leaders else ""))
        ax.plot(*p[:, :1], "o", color=line.get_color())
    final = run.positions[:, :, -1]
    for i, j in np.asarray(s.edges):
        ax.plot(*np.stack([final[i], final[j]], axis=1), "k:", lw=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if three_d:
        ax.set_zlabel("z [m]")
    else:
        ax.axis("equal")
    ax.set_title(f"{s.name}: trajectories (o start, dotted: final edges)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths = [os.path.join(folder, "trajectories.png")]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 4))
    errors = run.bearing_errors()
    for k, (i, j) in enumerate(np.asarray(s.edges)):
        ax.plot(run.times, errors[k], label=f"{i}->{j}")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("||g* - g|| [-]")
    ax.set_title("bearing errors")
    ax.grid(True)
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    paths.append(os.path.join(folder, "errors.png"))
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


# ---- the built-in formation scenarios ---------------------------------
def bearing_leaderless():
    square = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0))
    return FormationScenario(
        name="bearing-leaderless",
        description="Four single integrators reach a square from bearings "
                    "only, no leader (Eq. 4.5); centroid and scale invariant.",
        target=square, edges=((0, 1), (1, 2), (2, 3), (3, 0), (0, 2)),
        initial=((0.3, -0.4), (1.6, 0.5), (2.4, 1.2), (-0.5, 1.5)),
        law="leaderless", duration=30.0)


def bearing_tracking():
    target = ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (1.0, 3.0))
    return FormationScenario(
        name="bearing-tracking",
        description="Two leaders, stationary for 10 s then at constant "
                    "velocity; three followers track p_f*(t) with the PI law "
                    "(Eq. 4.26).",
        target=target,
        edges=((2, 1), (2, 3), (3, 0), (3, 2), (2, 0), (4, 2), (4, 3)),
        initial=((0.0, 0.0), (2.0, 0.0), (2.6, 1.2), (-0.4, 2.5), (1.5, 2.4)),
        law="proportional-integral", leaders=(0, 1),
        leader_velocity=((0.0, (0.0, 0.0)), (10.0, (0.1, 0.05))),
        gain=3.0, integral_gain=3.0, duration=40.0)


def bearing_quadrotors():
    target = ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.0, 1.8, 0.0),
              (1.0, 0.6, 1.6))
    edges = tuple((i, j) for i in range(4) for j in range(4) if i != j)
    return FormationScenario(
        name="bearing-quadrotors",
        description="Four quadrotors on the simplified model 4.6 reach a "
                    "tetrahedron from bearings in their own yaw frames "
                    "(Eq. 4.13-4.14).",
        target=target, edges=edges,
        initial=((0.3, -0.3, 0.2), (2.2, 0.4, -0.2), (0.6, 2.1, 0.3),
                 (1.3, 0.9, 1.2)),
        target_headings=(0.0, 0.0, 0.0, 0.0),
        initial_headings=(0.2, -0.3, 0.4, 0.1),
        law="yaw", gain=1.0, duration=30.0)


FORMATION_SCENARIOS = {
    "bearing-leaderless": bearing_leaderless,
    "bearing-tracking": bearing_tracking,
    "bearing-quadrotors": bearing_quadrotors,
}
