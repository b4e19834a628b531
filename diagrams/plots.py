"""PNG figures of a run, like the thesis' figures: trajectories against the
reference, errors, velocities, and actuator signals with their limits."""

import gc
import os

import numpy as np
from matplotlib.figure import Figure

from bearing_formation.diagrams.clearance import (
    SEPARATION_TIME_S, agent_clearance)
from bearing_formation.diagrams.metrics import (
    _bearings, chord_to_degrees, degrees_to_chord, edges_of, settling_time)
from bearing_formation.diagrams.scenario import TrackingSpec
from bearing_formation.systems.bearing import normalized_desired_bearing
from bearing_formation.systems.distance_follower import polar_coordinates


def save_figure(fig, folder, name, dpi=110):
    """Lays out and writes a `Figure` to folder/name; returns the path."""
    path = os.path.join(folder, name)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    # Freed now, not when the collector next runs (a Figure is a web of
    # cycles): the six figures of `team` peaked 8 MB higher one on another.
    fig.clear()
    gc.collect()
    return path


_save = save_figure


def _circle(centre, radius, z=None, count=49):
    angle = np.linspace(0.0, 2.0 * np.pi, count)
    points = [centre[0] + radius * np.cos(angle),
              centre[1] + radius * np.sin(angle)]
    return points if z is None else points + [np.full(count, z)]


def _box_edges(centre, size):
    """The 12 edges of an axis-aligned box as (3, 2) segments."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                        for sz in (-1, 1)]) * np.asarray(size) / 2 + centre
    return [corners[[i, j]].T for i in range(8) for j in range(i + 1, 8)
            if np.count_nonzero(corners[i] != corners[j]) == 1]


def draw_obstacles(ax, obstacles, three_d=False):
    """Draws each obstacle: its x-y outline, or its wireframe in 3-D."""
    style = {"color": "0.35", "lw": 1.0}
    for k, obstacle in enumerate(obstacles):
        label = {"label": "obstacles"} if k == 0 else {}
        c = np.asarray(obstacle.center)
        if obstacle.shape == "box":
            if three_d:
                for j, edge in enumerate(_box_edges(c, obstacle.size)):
                    ax.plot(*edge, **style, **(label if j == 0 else {}))
            else:
                (x0, x1), (y0, y1) = [(c[i] - obstacle.size[i] / 2,
                                       c[i] + obstacle.size[i] / 2)
                                      for i in (0, 1)]
                ax.fill([x0, x1, x1, x0], [y0, y0, y1, y1], alpha=0.3,
                        **style, **label)
        elif not three_d:
            ax.fill(*_circle(c, obstacle.radius), alpha=0.3, **style, **label)
        elif obstacle.shape == "sphere":
            for j, z in enumerate(np.linspace(-0.9, 0.9, 5)):
                ax.plot(*_circle(c, obstacle.radius * np.sqrt(1 - z * z),
                                 c[2] + z * obstacle.radius), **style,
                        **(label if j == 0 else {}))
        else:
            half = obstacle.height / 2
            for j, z in enumerate((c[2] - half, c[2] + half)):
                ax.plot(*_circle(c, obstacle.radius, z), **style,
                        **(label if j == 0 else {}))
            for angle in np.linspace(0, 2 * np.pi, 4, endpoint=False):
                x = c[0] + obstacle.radius * np.cos(angle)
                y = c[1] + obstacle.radius * np.sin(angle)
                ax.plot([x, x], [y, y], [c[2] - half, c[2] + half], **style)


def plot_trajectories(run, folder):
    has_air = any(a.kind == "quadrotor" for a in run.scenario.agents)
    fig = Figure(figsize=(12 if has_air else 7, 5.5))
    ax = fig.add_subplot(1, 2 if has_air else 1, 1)
    tracker = next(a for a in run.scenario.agents if a.role != "follower")
    reference = run.reference_positions(tracker.name)
    ax.plot(reference[0], reference[1], "k--", lw=1, label="reference")
    draw_obstacles(ax, run.scenario.obstacles)
    for name, log in run.agents.items():
        line, = ax.plot(log.pose[0], log.pose[1], label=name)
        ax.plot(log.pose[0, 0], log.pose[1, 0], "o", color=line.get_color())
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectories (x-y); o marks the start")
    ax.axis("equal")
    ax.grid(True)
    ax.legend()
    if has_air:
        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        ax3.plot(*reference, "k--", lw=1, label="reference")
        draw_obstacles(ax3, run.scenario.obstacles, three_d=True)
        for name, log in run.agents.items():
            ax3.plot(log.pose[0], log.pose[1], log.pose[2], label=name)
        ax3.set_xlabel("x [m]")
        ax3.set_ylabel("y [m]")
        ax3.set_zlabel("z [m]")
        ax3.set_title("trajectories (3-D)")
        ax3.legend()
    return _save(fig, folder, "trajectories.png")


def _mark_faults(ax, scenario, agent):
    """Shades the windows of the faults on `agent` (a dashed red line for a
    step change), labelled by type."""
    for fault in scenario.faults_of(agent):
        for start, end in fault.windows():
            if end > start:
                ax.axvspan(start, end, color="r", alpha=0.15,
                           label=fault.type)
            else:
                ax.axvline(start, color="r", ls=":", lw=1.2,
                           label=fault.type)


def plot_errors(run, folder):
    trackers = [a for a in run.scenario.agents
                if isinstance(a.controller, TrackingSpec)]
    edges = edges_of(run.scenario)
    rows = len(trackers) + len(edges)
    fig = Figure(figsize=(9, 2.8 * rows))
    axes = fig.subplots(rows, 1, squeeze=False)
    axes = axes[:, 0]
    k = 0
    for agent in trackers:
        log = run.agents[agent.name]
        error = run.reference_positions(agent.name) - log.pose[:3]
        for i, axis in enumerate("xyz"):
            if agent.kind == "unicycle" and axis == "z":
                continue
            axes[k].plot(log.times, error[i], label=f"e_{axis}")
        axes[k].plot(log.times, np.linalg.norm(error, axis=0), "k",
                     lw=1, label="||e||")
        axes[k].set_ylabel("error [m]")
        axes[k].set_title(f"{agent.name}: tracking error p_ref - p")
        k += 1
    for observer, target, desired, kind in edges:
        a, b = run.agents[observer], run.agents[target]
        if desired is not None:
            g = _bearings(a.pose, b.pose)
            g_star = normalized_desired_bearing(desired, warn=False)
            for i, axis in enumerate("xyz"):
                axes[k].plot(a.times, g_star[i] - g[i], label=f"e_g{axis}")
            axes[k].plot(a.times, np.linalg.norm(g_star[:, None] - g,
                                                 axis=0), "k", lw=1,
                         label="||g* - g||")
            axes[k].set_ylabel("bearing error, chord [-]")
            axes[k].secondary_yaxis(
                "right", functions=(chord_to_degrees, degrees_to_chord)) \
                .set_ylabel("angle [deg]")
            settled = settling_time(a.times, np.linalg.norm(
                g_star[:, None] - g, axis=0))
            if settled is not None:
                axes[k].axvline(settled, color="0.5", ls="--", lw=0.8,
                                label=f"settled ({settled:.1f} s)")
            _mark_faults(axes[k], run.scenario, observer)
            axes[k].set_title(f"bearing error {observer} -> {target}")
        else:
            polar = np.array([polar_coordinates(a.pose[:, i], b.pose[:, i])
                              for i in range(a.pose.shape[1])]).T
            axes[k].plot(a.times, polar[0], label="rho [m]")
            axes[k].plot(a.times, polar[1], label="alpha [rad]")
            axes[k].set_ylabel("rho [m], alpha [rad]")
            axes[k].set_title(f"distance and angle {observer} -> {target}")
        k += 1
    for ax in axes:
        ax.grid(True)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, folder, "errors.png")


def plot_velocities(run, folder):
    fig = Figure(figsize=(9, 9))
    axes = fig.subplots(4, 1, sharex=True)
    labels = ["v_x [m/s]", "v_y [m/s]", "v_z [m/s]", "heading rate [rad/s]"]
    for name, log in run.agents.items():
        for i in range(4):
            axes[i].plot(log.times, log.velocity[i], label=name)
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label)
        ax.grid(True)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("world velocities")
    axes[-1].set_xlabel("time [s]")
    return _save(fig, folder, "velocities.png")


def plot_actuators(run, folder):
    names = list(run.agents)
    fig = Figure(figsize=(9, 2.8 * len(names)))
    axes = fig.subplots(len(names), 1, squeeze=False, sharex=True)
    for ax, name in zip(axes[:, 0], names):
        log = run.agents[name]
        handles = run.built.agents[name]
        limit = handles.actuator_limit
        if handles.spec.kind == "unicycle":
            labels, unit = ["w_R", "w_L"], "wheel speed [rad/s]"
            ax.axhline(-limit, color="r", ls="--", lw=1)
        else:
            labels = [f"rotor {i + 1}" for i in range(4)]
            unit = "rotor speed [rad/s]"
            ax.axhline(0.0, color="r", ls="--", lw=1)
        ax.axhline(limit, color="r", ls="--", lw=1, label="limits")
        for i, label in enumerate(labels):
            ax.plot(log.times, log.actuator[i], label=label, lw=1)
        ax.set_ylabel(unit)
        ax.set_title(f"{name}: actuators")
        ax.grid(True)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    return _save(fig, folder, "actuators.png")


def plot_mpc_inputs(run, folder):
    """Each MPC follower's commands with their bounds (Fig. 5.4-5.6)."""
    followers = [name for name in run.built.mpcs]
    if not followers:
        return None
    rows = len(followers)
    fig = Figure(figsize=(12, 3.0 * rows))
    axes = fig.subplots(rows, 2, squeeze=False)
    for row, name in zip(axes, followers):
        log = run.agents[name]
        model = run.built.mpcs[name].model
        if run.built.agents[name].spec.kind == "quadrotor":
            for i, label in enumerate(("tau_x", "tau_y", "tau_z")):
                row[0].plot(log.times, log.command[i], label=label, lw=1)
            for bound in (model.input_lower[0], model.input_upper[0]):
                row[0].axhline(bound, color="r", ls="--", lw=1)
            row[0].set_ylabel("torque [N m]")
            row[1].plot(log.times, log.command[3], label="T", lw=1)
            for bound in (model.input_lower[3], model.input_upper[3]):
                row[1].axhline(bound, color="r", ls="--", lw=1)
            row[1].set_ylabel("thrust [N]")
        else:
            params = run.built.agents[name].plant.params
            row[0].plot(log.times, log.command[0], label="v", lw=1)
            for bound in (-params.max_speed, params.max_speed):
                row[0].axhline(bound, color="r", ls="--", lw=1)
            row[0].set_ylabel("v [m/s]")
            row[1].plot(log.times, log.command[1], label="w", lw=1)
            for bound in (-params.max_turn_rate, params.max_turn_rate):
                row[1].axhline(bound, color="r", ls="--", lw=1)
            row[1].set_ylabel("w [rad/s]")
        for ax in row:
            ax.set_title(f"{name}: MPC command (dashed: bounds)")
            ax.grid(True)
            ax.legend(loc="upper right", fontsize=8)
            ax.set_xlabel("time [s]")
    return _save(fig, folder, "mpc_inputs.png")


def plot_clearance(run, folder):
    """Each agent's smallest clearance to any agent or obstacle against
    time (centre distance minus radii; below zero: a collision)."""
    fig = Figure(figsize=(9, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for agent in run.scenario.agents:
        clearance = agent_clearance(run, agent.name)
        if clearance is not None:
            ax.plot(run.agents[agent.name].times, clearance,
                    label=f"{agent.name} (r = {agent.body_radius:.2f} m)")
    ax.axhline(0.0, color="r", ls="--", lw=1, label="contact")
    ax.axvline(SEPARATION_TIME_S, color="0.5", ls=":", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("clearance [m]")
    ax.set_title("smallest clearance of each agent (agents and obstacles)")
    ax.grid(True)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, folder, "clearance.png")


def plot_run(run, folder):
    """Writes every figure of a robot run into `folder`; returns their
    paths (a formation run of Ch. 4 plots itself: `run.plot(folder)`)."""
    os.makedirs(folder, exist_ok=True)
    paths = [plot_trajectories(run, folder), plot_errors(run, folder),
             plot_velocities(run, folder), plot_actuators(run, folder)]
    if len(run.scenario.agents) > 1 or run.scenario.obstacles:
        paths.append(plot_clearance(run, folder))
    inputs = plot_mpc_inputs(run, folder)
    return paths + ([inputs] if inputs else [])
