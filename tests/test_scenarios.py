"""The built-in scenarios: full 50-s runs of the single-agent and distance
scenarios, short closed-loop runs of the MPC ones (the 50-s MPC runs are
marked slow: `pytest -m slow`)."""

import dataclasses
import math

import numpy as np
import pytest

from diagrams.build import build
from diagrams.library import get_scenario, scenario_names
from diagrams.metrics import summarize
from diagrams.scenario import (
    AgentSpec,
    DistanceFollowerSpec,
    MpcSpec,
    NoiseSpec,
    Scenario,
)

EXPECTED = {"ugv-tracking", "uav-tracking", "ugv-distance-lf", "ugv-ugv",
            "uav-uav", "uav-ugv", "uav-2ugv", "team", "team-noise",
            "bearing-leaderless", "bearing-tracking", "bearing-quadrotors"}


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
    # The unicycles first turn towards the formation point, which raises
    # the bearing error in their own frame for a few seconds.
    ("uav-uav", 2.0), ("uav-2ugv", 12.0), ("ugv-ugv", 5.0)])
def test_mpc_scenarios_start_reducing_the_bearing_error(name, duration):
    built = build(get_scenario(name))
    run = built.simulate(duration)
    summary = summarize(run)
    initial = {}
    for observer, target, desired, _ in __import__(
            "diagrams.metrics", fromlist=["edges_of"]).edges_of(
            built.scenario):
        a, b = run.agents[observer], run.agents[target]
        from diagrams.metrics import _bearings
        from systems.bearing import normalized_desired_bearing
        g = _bearings(a.pose[:, :1], b.pose[:, :1])[:, 0]
        initial[(observer, target)] = np.linalg.norm(
            normalized_desired_bearing(desired) - g)
    for edge, final in _bearing_errors(summary).items():
        assert final < 0.8 * initial[edge], edge
    for name_, agent in summary["agents"].items():
        assert agent["actuator_peak"] <= agent["actuator_limit"] + 1e-9
    for stats in summary["mpc"].values():
        assert stats["solves"] == pytest.approx(duration / 0.001, abs=2)
        assert stats["step_time_s"]["median"] > 0


def test_team_runs_in_one_diagram_and_the_seed_makes_noise_repeatable():
    built = build(get_scenario("team-noise"))
    names = {built.diagram.GetSystems()[i].get_name()
             for i in range(len(built.diagram.GetSystems()))}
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


def test_noise_for_an_unknown_agent_is_rejected():
    with pytest.raises(ValueError, match="noise.velocity.ghost"):
        Scenario(name="x", description="x", agents=[_agent()],
                 noise=NoiseSpec(velocity={"ghost": (1.0, 0.0, 0.0)}))


def test_quadrotor_follower_needs_a_quadrotor_leader():
    scenario = Scenario(
        name="x", description="x",
        agents=[_agent(role="leader"),
                _agent(name="q", kind="quadrotor", role="follower",
                       position=(0.0, 0.0, 1.0),
                       controller=MpcSpec(leader="ugv"))])
    with pytest.raises(ValueError, match="quadrotor leader"):
        build(scenario)


def test_bad_mpc_weights_in_a_scenario_are_rejected_at_build():
    scenario = get_scenario("uav-ugv")
    agents = [dataclasses.replace(a, controller=dataclasses.replace(
        a.controller, weights={"L": [1.0, -2.0, 3.0]}))
        if a.name == "ugv_1" else a for a in scenario.agents]
    with pytest.raises(ValueError, match="weights.L"):
        build(scenario.replace(agents=agents))
