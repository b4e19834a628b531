"""A `Run` -> the `summary.json` contract (keys are added, never renamed).

Times are in seconds, distances in metres, angles in radians. Bearings and
distances are computed from the true logged poses (not the noisy
measurements), so they judge what the formation really did.
"""

import itertools

import numpy as np

from bearing_formation.diagrams.scenario import DistanceFollowerSpec, MpcSpec, TrackingSpec
from bearing_formation.systems.bearing import normalized_desired_bearing
from bearing_formation.systems.distance_follower import polar_coordinates
from bearing_formation.systems.quadrotor import mapper_clips

# rotor_clip_fraction counts the time after the start-up second.
CLIP_AFTER_S = 1.0


def _final_and_max_after(times, values, after):
    mask = times >= after
    late = values[mask] if np.any(mask) else values[-1:]
    return float(values[-1]), float(np.max(late))


def _bearings(observer_pose, target_pose):
    """g (3, n) from observer to target in the observer's heading frame."""
    e = target_pose[:3] - observer_pose[:3]
    e = e / np.linalg.norm(e, axis=0)
    c, s = np.cos(observer_pose[3]), np.sin(observer_pose[3])
    return np.array([c * e[0] + s * e[1], -s * e[0] + c * e[1], e[2]])


def edges_of(scenario):
    """Sensing edges (observer, observed, desired bearing or None, kind)."""
    edges = []
    for agent in scenario.agents:
        controller = agent.controller
        if isinstance(controller, DistanceFollowerSpec):
            edges.append((agent.name, controller.leader, None, "distance"))
        elif isinstance(controller, MpcSpec):
            edges.append((agent.name, controller.leader,
                          controller.desired_bearing, "bearing"))
            if controller.reverse_desired_bearing is not None:
                edges.append((controller.leader, agent.name,
                              controller.reverse_desired_bearing, "bearing"))
    return edges


def summarize(run):
    """The summary dictionary of a run."""
    from bearing_formation.diagrams.formation import FormationRun, summarize_formation
    if isinstance(run, FormationRun):
        return summarize_formation(run)
    scenario = run.scenario
    summary = {
        "scenario": scenario.name,
        "duration_s": float(run.duration),
        "wall_time_s": float(run.wall_time),
        "seed": None if run.seed is None else int(run.seed),
        "agents": {},
        "edges": [],
        "mpc": {},
    }
    for agent in scenario.agents:
        log = run.agents[agent.name]
        handles = run.built.agents[agent.name]
        entry = {
            "kind": agent.kind,
            "role": agent.role,
            "final_position": [float(v) for v in log.pose[:3, -1]],
            "actuator_peak": float(np.max(np.abs(log.actuator))),
            "actuator_limit": float(handles.actuator_limit),
        }
        if isinstance(agent.controller, TrackingSpec):
            error = np.linalg.norm(
                log.pose[:3] - run.reference_positions(agent.name), axis=0)
            final, late = _final_and_max_after(log.times, error, 10.0)
            entry["tracking_error_m"] = {"final": final, "max_after_10s": late}
        if agent.kind == "quadrotor":
            entry["max_abs_yaw_rad"] = float(np.max(np.abs(log.pose[3])))
            # The command logged is the wrench into the mapper.
            late = log.times >= CLIP_AFTER_S
            clips = mapper_clips(handles.plant.params, log.command[:, late])
            entry["rotor_clip_fraction"] = float(np.mean(clips)) \
                if clips.size else 0.0
        summary["agents"][agent.name] = entry
    for observer, target, desired, kind in edges_of(scenario):
        a, b = run.agents[observer], run.agents[target]
        times = a.times
        distance = np.linalg.norm(b.pose[:3] - a.pose[:3], axis=0)
        velocity_error = np.linalg.norm(b.velocity[:3] - a.velocity[:3],
                                        axis=0)
        edge = {"from": observer, "to": target}
        if desired is not None:
            g_star = normalized_desired_bearing(desired, warn=False)
            error = np.linalg.norm(
                g_star[:, None] - _bearings(a.pose, b.pose), axis=0)
            final, late = _final_and_max_after(times, error, 20.0)
            edge["bearing_error"] = {"final": final, "max_after_20s": late}
        final, late = _final_and_max_after(times, velocity_error, 20.0)
        edge["velocity_error_mps"] = {"final": final, "max_after_20s": late}
        edge["distance_m"] = {"final": float(distance[-1]),
                              "min": float(np.min(distance))}
        if kind == "distance":
            _, alpha, _ = polar_coordinates(a.pose[:, -1], b.pose[:, -1])
            edge["angle_rad"] = {"final": float(alpha)}
        summary["edges"].append(edge)
    for name, stats in run.mpc_stats.items():
        summary["mpc"][name] = stats
    separations = [np.min(np.linalg.norm(
        run.agents[i].pose[:3] - run.agents[j].pose[:3], axis=0))
        for i, j in itertools.combinations(run.agents, 2)]
    summary["min_separation_m"] = float(min(separations)) if separations \
        else None
    return summary
