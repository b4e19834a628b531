"""A `Run` -> the `summary.json` contract (keys are added, never renamed).

Times are in seconds, distances in metres, angles in radians unless a key
says otherwise (`bearing_angle_deg`); `bearing_error` is the chord
||g* - g|| between unit vectors (0 to 2), not an angle. Bearings and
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


#: A bearing error counts as settled below this chord (about 2.9 deg).
SETTLED_BELOW = 0.05


def _max_last(times, values, window):
    """The largest value over the last `window` seconds of the run."""
    return float(np.max(values[times >= times[-1] - window]))


def settling_time(times, values, threshold=SETTLED_BELOW):
    """The first time after which `values` stay below `threshold` (the
    first sample if they always do), or None if the last sample is not
    below it."""
    above = np.flatnonzero(values >= threshold)
    if above.size == 0:
        return float(times[0])
    if above[-1] == values.size - 1:
        return None
    return float(times[above[-1] + 1])


def chord_to_degrees(chord):
    """The angle between two unit vectors from the chord ||a - b|| (0 to 2)
    between them: 2 asin(chord / 2), in degrees."""
    return np.degrees(2.0 * np.arcsin(np.clip(np.asarray(chord) / 2.0,
                                              0.0, 1.0)))


def degrees_to_chord(degrees):
    """The inverse of `chord_to_degrees`."""
    return 2.0 * np.sin(np.radians(np.clip(degrees, 0.0, 180.0)) / 2.0)


def bearing_error_figures(times, error):
    """The `bearing_error` (chord) and `bearing_angle_deg` entries of an
    edge from its chord error against time."""
    final, late = _final_and_max_after(times, error, 20.0)
    last = _max_last(times, error, 10.0)
    chord = {"final": final, "max_after_20s": late, "max_last_10s": last,
             "settling_time_s": settling_time(times, error)}
    angle = {key: float(chord_to_degrees(chord[key]))
             for key in ("final", "max_after_20s", "max_last_10s")}
    return chord, angle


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
    """The summary dictionary of a run of either family (`run.summary()`)."""
    return run.summary()


def summarize_agents(run):
    """The summary dictionary of a run of an agent scenario."""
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
            edge["bearing_error"], edge["bearing_angle_deg"] = \
                bearing_error_figures(times, error)
            if scenario.faults:
                edge["recovery_time_s"] = recovery_times(
                    scenario, observer, times, error)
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
    if scenario.faults:
        summary["faults"] = fault_summary(run)
    # Bodies with a size: clearances to agents and obstacles, collisions.
    from bearing_formation.diagrams.clearance import clearance_summary
    safety = clearance_summary(run)
    for name, entry in safety.pop("agents").items():
        summary["agents"][name].update(entry)
    summary.update(safety)
    return summary


def recovery_time(times, error, end, until=np.inf, threshold=SETTLED_BELOW):
    """Seconds from `end` until `error` is back below `threshold` for good,
    up to `until` (the next fault's start, or the end of the run): 0 when
    it stays below from `end` on, None if it is not below at `until`."""
    after = (times >= end - 1e-9) & (times < until)
    if not np.any(after):
        return None
    settled = settling_time(times[after], error[after], threshold)
    return None if settled is None else float(max(0.0, settled - end))


def recovery_times(scenario, observer, times, error):
    """`recovery_time_s` of an edge: one entry per window of a fault on
    its observer (a dropout, a burst of loss, a rotor or wheel change)."""
    windows = [(k, fault, start, end)
               for k, fault in enumerate(scenario.faults)
               if fault.agent == observer
               for start, end in fault.windows() if end <= times[-1]]
    entries = []
    for k, fault, start, end in windows:
        later = [s for _, _, s, _ in windows if s > end]
        entries.append({"fault": k, "type": fault.type,
                        "window_s": [start, end],
                        "recovery_time_s": recovery_time(
                            times, error, end, min(later, default=np.inf))})
    return entries


def fault_summary(run):
    """`faults`: each injected fault, its settings and what it did."""
    from bearing_formation.diagrams.scenario_io import _to_dict
    entries = []
    for fault in run.scenario.faults:
        entry = _to_dict(fault)
        counts = run.fault_counts.get(fault.agent, {})
        handling = run.mpc_stats.get(fault.agent, {}).get(
            "fault_handling", {})
        if fault.type == "bearing_dropout":
            entry["counts"] = {
                "steps_without_measurement": int(counts["bearing"][1]),
                "steps_predicted": handling["predicted_steps"]}
        elif fault.type == "bearing_outliers":
            entry["counts"] = {"injected": int(counts["bearing"][0]),
                               "rejected": handling["rejected_bearings"]}
        elif fault.type in ("message_loss", "message_delay"):
            entry["counts"] = {"lost": int(counts["message"][0]),
                               "max_message_age_s":
                                   float(counts["message"][1])}
        elif fault.type == "solver_failure":
            stats = run.mpc_stats[fault.agent]
            entry["counts"] = {
                "forced": handling["forced_failures"],
                "failures": stats["failures"],
                "max_consecutive_failures":
                    handling["max_consecutive_failures"],
                "cold_restarts": handling["cold_restarts"]}
        elif fault.type == "rotor_efficiency":
            log = run.agents[fault.agent]
            after = log.times >= fault.start
            if np.any(after):
                z = log.pose[2, after]
                entry["counts"] = {"altitude_loss_m": float(z[0] - z.min())}
        entries.append(entry)
    return entries
