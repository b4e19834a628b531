"""The 50-s fault targets of issue 16 on the team (slow: minutes each)."""

import dataclasses

import numpy as np
import pytest

import bearing_formation
from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.scenario import FaultSpec

FOLLOWERS = ("uav_follower", "ugv_1", "ugv_2")


def _team_with(*faults):
    return bearing_formation.load_scenario("team").replace(
        faults=tuple(FaultSpec(**f) for f in faults))


def _on_every_follower(**fault):
    """The 50-s team summary with `fault` on each follower (seed 0)."""
    return build(_team_with(*[dict(fault, agent=a) for a in FOLLOWERS])
                 ).simulate(seed=0).summary()


def _final_errors(summary):
    return {e["from"]: e["bearing_error"]["final"] for e in summary["edges"]}


@pytest.mark.slow
def test_a_one_second_dropout_on_every_follower_is_recovered():
    summary = _on_every_follower(type="bearing_dropout", start=25.0,
                                 duration=1.0)
    for edge in summary["edges"]:
        assert edge["bearing_error"]["final"] < 0.01, edge
        (window,) = edge["recovery_time_s"]
        assert window["recovery_time_s"] is not None
        assert window["recovery_time_s"] < 5.0, edge
    for fault in summary["faults"]:
        assert fault["counts"]["steps_without_measurement"] == 1000


@pytest.mark.slow
def test_ten_percent_message_loss_on_every_link():
    summary = _on_every_follower(type="message_loss", probability=0.1)
    assert max(_final_errors(summary).values()) < 0.02, summary["edges"]
    for fault in summary["faults"]:
        assert 4000 < fault["counts"]["lost"] < 6000


@pytest.mark.slow
def test_five_percent_forced_solver_failures_on_every_mpc():
    summary = _on_every_follower(type="solver_failure", probability=0.05)
    assert max(_final_errors(summary).values()) < 0.02, summary["edges"]
    for fault in summary["faults"]:
        assert fault["counts"]["max_consecutive_failures"] < 10
        assert 2000 < fault["counts"]["forced"] < 3000


@pytest.mark.slow
def test_a_worn_rotor_keeps_the_default_quadrotor_flying():
    # Its disturbance observer (on by default) makes it offset-free; with
    # it off the follower sinks 1.06 m (README).
    scenario = _team_with(dict(type="rotor_efficiency", agent="uav_follower",
                               rotor=0, factor=0.8, start=25.0))
    run = build(scenario).simulate(seed=0)
    summary = run.summary()
    assert summary["faults"][0]["counts"]["altitude_loss_m"] < 0.2
    assert _final_errors(summary)["uav_follower"] < 0.05
    assert np.all(np.isfinite(run.agents["uav_follower"].pose))
