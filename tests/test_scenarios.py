"""The built-in scenarios: full 50-s runs of the single-agent and distance
scenarios, short closed-loop runs of the MPC ones (the 50-s MPC runs are
marked slow: `pytest -m slow`)."""

import dataclasses
import math

import numpy as np
import pytest

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario, scenario_names
from bearing_formation.diagrams.metrics import summarize
from bearing_formation.diagrams.scenario import (
    AgentSpec,
    DistanceFollowerSpec,
    MpcSpec,
    NoiseSpec,
    Scenario,
)

EXPECTED = {"ugv-tracking", "uav-tracking", "ugv-distance-lf", "ugv-ugv",
            "uav-uav", "uav-ugv", "uav-2ugv", "team", "team-noise",
            "bearing-leaderless", "bearing-tracking", "bearing-quadrotors",
            "team-faults", "team-obstacles"}


def _run(name, duration=None, seed=None):
    built = build(get_scenario(name))
    return built, summarize(built.simulate(duration, seed=seed))


def test_every_scenario_of_the_spec_is_built_in():
    assert set(scenario_names()) == EXPECTED


def test_ugv_tracking_meets_its_targets_over_50_s():
    built, summary = _run("ugv-tracking")
    assert built.diagram.get_name() == "ugv-tracking"
    ugv = summary["agents"]["ugv"]
    assert ugv["tracking_error_m"]["final"] < 1e-3
    assert ugv["tracking_error_m"]["max_after_10s"] < 5e-3
    assert ugv["actuator_peak"] <= 20.0 + 1e-9
    # The start saturates the wheels (Fig. 2.8).
    assert ugv["actuator_peak"] > 19.9


def test_uav_tracking_meets_its_targets_over_50_s():
    _, summary = _run("uav-tracking")
    uav = summary["agents"]["uav"]
    assert uav["tracking_error_m"]["final"] < 2e-3
    assert uav["tracking_error_m"]["max_after_10s"] < 1e-2
    assert uav["actuator_peak"] <= 1100.0 + 1e-9
    assert uav["max_abs_yaw_rad"] < 1e-6


def test_distance_leader_follower_meets_its_targets_over_50_s():
    _, summary = _run("ugv-distance-lf")
    (edge,) = summary["edges"]
    assert (edge["from"], edge["to"]) == ("ugv_follower", "ugv_leader")
    assert abs(edge["distance_m"]["final"] - 0.3) < 5e-3
    assert abs(edge["angle_rad"]["final"] - math.pi / 6) < 0.01
    assert summary["agents"]["ugv_follower"]["actuator_peak"] <= 20 + 1e-9


def _bearing_errors(summary):
    return {(e["from"], e["to"]): e["bearing_error"]["final"]
            for e in summary["edges"] if "bearing_error" in e}


@pytest.mark.parametrize("name, duration", [
    ("uav-uav", 2.0), ("uav-2ugv", 8.0), ("ugv-ugv", 5.0)])
def test_mpc_scenarios_start_reducing_the_bearing_error(name, duration):
    from bearing_formation.diagrams.metrics import _bearings, edges_of
    from bearing_formation.systems.bearing import normalized_desired_bearing
    built = build(get_scenario(name))
    run = built.simulate(duration)
    summary = summarize(run)
    for observer, target, desired, _ in edges_of(built.scenario):
        a, b = run.agents[observer], run.agents[target]
        g_star = normalized_desired_bearing(desired, warn=False)
        g = _bearings(a.pose, b.pose)
        if a.pose[2, 0] == 0.0 and b.pose[2, 0] > 0.0:
            # A unicycle below a quadrotor first turns towards its place,
            # which raises the error in its own frame for a few seconds;
            # the elevation, which only the distance sets, falls at once.
            error = np.abs(g[2] - g_star[2])
        else:
            error = np.linalg.norm(g_star[:, None] - g, axis=0)
        assert error[-1] < 0.8 * error[0], (observer, target)
    for agent in summary["agents"].values():
        assert agent["actuator_peak"] <= agent["actuator_limit"] + 1e-9
    for stats in summary["mpc"].values():
        assert stats["solves"] == pytest.approx(duration / 0.001, abs=2)
        assert stats["failures"] == 0
    for name_, mpc in built.mpcs.items():
        # Every command respected the MPC's input bounds.
        command = run.agents[name_].command
        values = mpc.model.input_matrix @ command
        tol = 1e-9 + 1e-6 * np.abs(mpc.model.input_upper)[:, None]
        assert np.all(values <= mpc.model.input_upper[:, None] + tol)
        assert np.all(values >= mpc.model.input_lower[:, None] - tol)


def test_team_runs_in_one_diagram_and_the_seed_makes_noise_repeatable():
    built = build(get_scenario("team-noise"))
    names = {system.get_name() for system in built.diagram.GetSystems()}
    # One subdiagram per agent; its MPC and noise sources inside it.
    names |= {inner.get_name() for system in built.diagram.GetSystems()
              if hasattr(system, "GetSystems")
              for inner in system.GetSystems()}
    for agent in ("uav_leader", "uav_follower", "ugv_1", "ugv_2",
                  "uav_follower_mpc", "ugv_1_mpc", "ugv_2_mpc",
                  "ugv_1_velocity_noise_source"):
        assert agent in names
    a = summarize(built.simulate(0.3, seed=4))
    b = summarize(built.simulate(0.3, seed=4))
    c = summarize(built.simulate(0.3, seed=5))
    for summary in (a, b, c):
        summary.pop("wall_time_s")
        summary.pop("mpc")
    assert a == b
    assert a != c


@pytest.mark.parametrize("seed", [1, 2])
def test_a_noisy_link_does_not_push_the_unicycles_together(seed):
    # The unicycles pass 0.3 m apart about 1 s in; a fused estimate started
    # from the first noisy message (sigma = 1 m/s) brought them to 0.02 m.
    run = build(get_scenario("team-noise")).simulate(1.3, seed=seed)
    gap = np.linalg.norm(run.agents["ugv_1"].pose[:3]
                         - run.agents["ugv_2"].pose[:3], axis=0)
    assert gap.min() > 0.25


def _agent(**changes):
    base = dict(name="ugv", kind="unicycle", role="tracker",
                position=(0.0, 0.0, 0.0))
    base.update(changes)
    return AgentSpec(**base)


@pytest.mark.parametrize("agents, match", [
    ([_agent(kind="boat")], r"agents\[0\].kind"),
    ([_agent(position=(0.0, 0.0))], r"agents\[0\].position"),
    ([_agent(position=(0.0, 0.0, 1.0))], "z = 0"),
    ([_agent(position=(0.0, float("nan"), 0.0))], "finite"),
    ([_agent(), _agent()], "duplicate"),
    ([_agent(), _agent(name="f", role="follower",
                       controller=DistanceFollowerSpec(leader="nobody"))],
     r"agents\[1\].controller.leader: unknown agent 'nobody'"),
    ([_agent(), _agent(name="f", role="follower", controller=MpcSpec(
        leader="ugv", desired_bearing=(0, 0, 0)))],
     "desired_bearing: must be nonzero"),
    ([_agent(), _agent(name="f", role="follower", controller=MpcSpec(
        leader="ugv", horizon=0))], "horizon"),
    ([_agent(), _agent(name="f", role="follower", controller=MpcSpec(
        leader="ugv", distance="guess"))], "distance"),
    ([_agent(name="f", role="follower")], "needs a distance or mpc"),
])
def test_invalid_scenarios_name_the_key_path(agents, match):
    with pytest.raises(ValueError, match=match):
        Scenario(name="x", description="x", agents=agents)


@pytest.mark.parametrize("g_star", [(0.0, 0.8, 0.6), (-0.6, 0.6, 0.52)])
def test_a_unicycle_follower_with_the_leader_abeam_or_behind_warns(g_star):
    agents = [_agent(name="lead", role="leader"),
              _agent(name="f", role="follower", controller=MpcSpec(
                  leader="lead", desired_bearing=g_star))]
    with pytest.warns(UserWarning, match=r"agents\[1\].controller."
                      r"desired_bearing \(f\).*g\*_x <= 0.*singular"):
        Scenario(name="x", description="x", agents=agents)


def test_a_unicycle_follower_with_the_leader_ahead_does_not_warn():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Scenario(name="x", description="x", agents=[
            _agent(name="lead", role="leader"),
            _agent(name="f", role="follower", controller=MpcSpec(
                leader="lead", desired_bearing=(0.6, 0.8, 0.0)))])


def test_noise_for_an_unknown_agent_is_rejected():
    with pytest.raises(ValueError, match="noise.velocity.ghost"):
        Scenario(name="x", description="x", agents=[_agent()],
                 noise=NoiseSpec(velocity={"ghost": (1.0, 0.0, 0.0)}))


def test_quadrotor_follower_of_a_unicycle_leader_hovers_level():
    scenario = Scenario(
        name="x", description="x",
        agents=[_agent(role="leader"),
                _agent(name="q", kind="quadrotor", role="follower",
                       position=(-0.5, 0.0, 1.0),
                       controller=MpcSpec(leader="ugv",
                                          desired_bearing=(0.9, 0.0, -0.4)))])
    built = build(scenario)
    run = built.simulate(1.0)
    summary = summarize(run)
    assert summary["mpc"]["q"]["failures"] == 0
    # It holds its height (thrust near hover) while it starts to follow.
    assert abs(run.agents["q"].pose[2, -1] - 1.0) < 0.3
    np.testing.assert_allclose(run.agents["q"].command[3, -1], 14.715,
                               rtol=0.2)


def test_bad_mpc_weights_in_a_scenario_are_rejected_at_build():
    scenario = get_scenario("uav-ugv")
    agents = [dataclasses.replace(a, controller=dataclasses.replace(
        a.controller, weights={"L": [1.0, -2.0, 3.0]}))
        if a.name == "ugv_1" else a for a in scenario.agents]
    with pytest.raises(ValueError, match="weights.L"):
        build(scenario.replace(agents=agents))


def test_summary_counts_the_time_the_wrench_mapper_clips():
    from bearing_formation.systems.quadrotor import (
        QuadrotorParams,
        mapper_clips,
    )
    built = build(get_scenario("uav-uav"))
    run = built.simulate(1.6)
    summary = summarize(run)
    for name in ("uav_leader", "uav_follower"):
        log = run.agents[name]
        late = log.times >= 1.0
        expected = np.mean(mapper_clips(QuadrotorParams(),
                                        log.command[:, late]))
        assert summary["agents"][name]["rotor_clip_fraction"] == expected
    # The follower plans within the rotor limits: nothing to clip.
    assert summary["agents"]["uav_follower"]["rotor_clip_fraction"] == 0.0


# ---- the 50-s MPC runs (pytest -m slow; minutes each) ------------------
def _edge(summary, observer):
    return next(e for e in summary["edges"] if e["from"] == observer)


def _assert_no_collision_after_2_s(summary):
    """Issue 15: the thesis' overlapping start is separated within 2 s."""
    from bearing_formation.diagrams.clearance import collisions_after
    assert collisions_after(summary["collisions"], 2.0) == []


@pytest.mark.slow
def test_uav_uav_meets_its_targets_over_50_s():
    _, summary = _run("uav-uav")
    edge = _edge(summary, "uav_follower")
    assert edge["bearing_error"]["final"] < 0.01
    assert edge["bearing_error"]["max_after_20s"] < 0.05
    assert edge["velocity_error_mps"]["max_after_20s"] < 0.02
    follower = summary["agents"]["uav_follower"]
    assert follower["max_abs_yaw_rad"] < 0.1
    assert follower["actuator_peak"] <= 1100.0 + 1e-9
    assert summary["mpc"]["uav_follower"]["failures"] == 0
    _assert_quadrotor_holds_its_bearing(summary, "uav_follower")
    _assert_no_collision_after_2_s(summary)


def _assert_quadrotor_holds_its_bearing(summary, follower):
    """Issue 10: no ripple after 20 s, and the rotors do what was planned."""
    error = _edge(summary, follower)["bearing_error"]
    assert error["max_after_20s"] < 0.015
    assert error["max_last_10s"] < 0.003
    assert error["final"] < 0.002
    assert summary["agents"][follower]["rotor_clip_fraction"] < 0.01


@pytest.mark.slow
def test_ugv_ugv_meets_its_target_over_50_s():
    _, summary = _run("ugv-ugv")
    assert _edge(summary, "ugv_follower")["bearing_error"]["final"] < 0.02
    _assert_no_collision_after_2_s(summary)


@pytest.mark.slow
@pytest.mark.parametrize("distance", ["true", "estimated"])
def test_team_meets_the_reachable_targets_over_50_s(distance):
    scenario = get_scenario("team")
    agents = [dataclasses.replace(a, controller=dataclasses.replace(
        a.controller, distance=distance))
        if isinstance(a.controller, MpcSpec) else a for a in scenario.agents]
    summary = summarize(build(scenario.replace(agents=agents)).simulate())
    uav = _edge(summary, "uav_follower")
    assert uav["bearing_error"]["final"] < 0.01
    assert uav["bearing_error"]["max_after_20s"] < 0.05
    assert uav["velocity_error_mps"]["max_after_20s"] < 0.02
    assert summary["agents"]["uav_follower"]["max_abs_yaw_rad"] < 0.1
    if distance == "true":
        _assert_unicycles_hold_their_bearing(summary, 0.02, 1e-3, 20.0)
    else:
        _assert_unicycles_hold_their_bearing(summary, 0.05, 5e-3)
    # No two robots meet (the unicycles' relative headings are free).
    assert summary["min_separation_m"] > 0.1
    _assert_quadrotor_holds_its_bearing(summary, "uav_follower")
    if distance == "true":  # estimated: the rows see the overlap late
        _assert_no_collision_after_2_s(summary)


@pytest.mark.slow
def test_team_faults_keeps_every_robot_clear_after_2_s():
    """Issue 15: every built-in MPC scenario, the faults' too (dropouts,
    outliers, lost and late messages, failed solves, a worn rotor)."""
    _, summary = _run("team-faults")
    _assert_no_collision_after_2_s(summary)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["team", "uav-uav", "team-noise"])
def test_thesis_start_is_separated_within_2_s(name):
    _, summary = _run(name, duration=5.0)
    _assert_no_collision_after_2_s(summary)


@pytest.mark.slow
def test_team_obstacles_goes_round_the_pillars_over_50_s():
    _, summary = _run("team-obstacles")
    assert summary["collisions"] == []
    assert summary["min_clearance_m"] >= 0.05
    assert all(s["failures"] == 0 for s in summary["mpc"].values())
    assert _edge(summary, "uav_follower")["bearing_error"]["final"] < 0.01
    for ugv in ("ugv_1", "ugv_2"):
        assert _edge(summary, ugv)["bearing_error"]["final"] < 0.02, ugv


def _assert_unicycles_hold_their_bearing(summary, max_after_20s, final,
                                         settling_s=None):
    unicycles = [name for name, agent in summary["agents"].items()
                 if agent["kind"] == "unicycle"
                 and agent["role"] == "follower"]
    assert unicycles
    for ugv in unicycles:
        error = _edge(summary, ugv)["bearing_error"]
        assert error["max_after_20s"] < max_after_20s, ugv
        assert error["final"] < final, ugv
        if settling_s is not None:
            assert error["settling_time_s"] is not None, ugv
            assert error["settling_time_s"] <= settling_s, ugv
        assert summary["agents"][ugv]["actuator_peak"] <= 20.0 + 1e-9
    assert all(s["failures"] == 0 for s in summary["mpc"].values())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["uav-ugv", "uav-2ugv"])
def test_unicycles_hold_their_own_frame_bearing_through_the_turns(name):
    # The bearing fixes only g* in the follower's own frame: it is fully
    # actuated while the leader is ahead (README, 'Unicycle followers').
    _, summary = _run(name)
    _assert_unicycles_hold_their_bearing(summary, 0.02, 1e-3, 20.0)
    assert summary["min_separation_m"] > 0.3
    _assert_no_collision_after_2_s(summary)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_team_noise_keeps_every_follower_near_its_bearing(seed):
    _, summary = _run("team-noise", seed=seed)
    for edge in summary["edges"]:
        assert edge["bearing_error"]["final"] < 0.1, edge["from"]
    _assert_unicycles_hold_their_bearing(summary, 0.1, 0.02)
