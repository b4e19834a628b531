"""Clearances and collisions of a run (the `summary.json` safety keys).

Every agent is a sphere of its `body_radius` about its logged position;
the clearance of two agents is their centre distance minus both radii, of
an agent and an obstacle the obstacle's exact signed distance to the
agent's centre minus the agent's radius. A collision is a stretch of log
samples with a clearance below zero.
"""

import itertools

import numpy as np

#: `collisions_after` of the issue's targets: the thesis' team starts with
#: its two quadrotors overlapping, and the MPC has 2 s to separate them.
SEPARATION_TIME_S = 2.0


def clearances(run):
    """{(name, name): clearance (n,) at the log times} for every pair of
    agents and every agent with every obstacle (agent first)."""
    scenario = run.scenario
    series = {}
    for a, b in itertools.combinations(scenario.agents, 2):
        distance = np.linalg.norm(run.agents[a.name].pose[:3]
                                  - run.agents[b.name].pose[:3], axis=0)
        series[(a.name, b.name)] = distance - a.body_radius - b.body_radius
    for agent in scenario.agents:
        for obstacle in scenario.obstacles:
            series[(agent.name, obstacle.name)] = obstacle.signed_distance(
                run.agents[agent.name].pose[:3]) - agent.body_radius
    return series


def collision_intervals(times, clearance):
    """[(first_time_s, duration_s)] of each stretch with clearance < 0; a
    stretch lasts until the first sample clear again (or the last one)."""
    inside = np.asarray(clearance) < 0.0
    if not np.any(inside):
        return []
    edges = np.diff(np.concatenate([[0], inside.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    intervals = []
    for start, end in zip(starts, ends):
        stop = times[min(end, len(times) - 1)]
        intervals.append((float(times[start]),
                          round(float(stop - times[start]), 9)))
    return intervals


def clearance_summary(run):
    """`collisions`, `min_clearance_m` (overall) and each agent's
    `min_clearance_m` and `radius_m` (entries of `summary["agents"]`)."""
    series = clearances(run)
    times = next(iter(run.agents.values())).times
    collisions = []
    for pair, clearance in series.items():
        for first, duration in collision_intervals(times, clearance):
            collisions.append({"between": list(pair), "first_time_s": first,
                               "duration_s": duration})
    collisions.sort(key=lambda c: (c["first_time_s"], c["between"]))
    agents = {}
    for agent in run.scenario.agents:
        mine = [np.min(c) for pair, c in series.items() if agent.name in pair]
        agents[agent.name] = {
            "radius_m": float(agent.body_radius),
            "min_clearance_m": float(min(mine)) if mine else None}
    overall = [float(np.min(c)) for c in series.values()]
    return {"collisions": collisions,
            "min_clearance_m": min(overall) if overall else None,
            "agents": agents}


def collisions_after(collisions, time_s=SEPARATION_TIME_S):
    """The collisions still going on (or starting) after `time_s`."""
    return [c for c in collisions
            if c["first_time_s"] + c["duration_s"] > time_s]


def agent_clearance(run, name):
    """The smallest clearance (n,) of agent `name` to any other body."""
    series = [c for pair, c in clearances(run).items() if name in pair]
    return np.min(series, axis=0) if series else None
