"""A formation run -> its `summary.json` (the keys of the robot scenarios,
plus `formation`)."""

import itertools

import numpy as np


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
