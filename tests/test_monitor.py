"""The attitude monitor reads the analytic plants from the root's
continuous state at once; it still names the agent whose state breaks,
and watches multibody quadrotors through their ports."""

import dataclasses
import re

import numpy as np
import pytest
from pydrake.systems.framework import EventStatus

import bearing_formation
from bearing_formation.diagrams import monitor
from bearing_formation.diagrams.build import build


def _failed(status):
    return status.severity() == EventStatus.Severity.kFailed


def _team():
    built = build(bearing_formation.load_scenario("team"))
    context = built.diagram.CreateDefaultContext()
    built.set_initial_conditions(context)
    return built, context


def test_the_offsets_are_where_each_plant_state_sits():
    built, context = _team()
    offsets = monitor._state_offsets(built.diagram, built.agents)
    x = context.get_continuous_state_vector().CopyToVector()
    for name, handles in built.agents.items():
        state = handles.system.GetOutputPort("state").Eval(
            handles.system.GetMyContextFromRoot(context))
        start = offsets[name]
        np.testing.assert_array_equal(x[start:start + state.size], state)
    assert len(set(offsets.values())) == len(offsets)


@pytest.mark.parametrize("agent, index, value, message", [
    ("uav_follower", 4, 1.5, r"uav_follower reached pitch 1\.500"),
    ("uav_leader", 4, -1.5, r"uav_leader reached pitch -1\.500"),
    ("ugv_2", 1, np.nan, r"ugv_2 has a non-finite state"),
    ("uav_leader", 8, np.inf, r"uav_leader has a non-finite state"),
])
def test_the_monitor_names_the_agent(agent, index, value, message):
    built, context = _team()
    check = monitor.attitude_monitor(built)
    assert not _failed(check(context))
    plant = built.agents[agent].plant.GetMyMutableContextFromRoot(context)
    x = plant.get_continuous_state_vector().CopyToVector()
    x[index] = value
    plant.SetContinuousState(x)
    status = check(context)
    assert _failed(status)
    assert re.search(message, status.message())


def test_a_non_plant_state_alone_is_not_a_plant_failure():
    # As before the fast path: only the plants' states are checked.
    built, context = _team()
    check = monitor.attitude_monitor(built)
    x = context.get_continuous_state_vector().CopyToVector()
    offsets = monitor._state_offsets(built.diagram, built.agents)
    plant_rows = {i for name, start in offsets.items() for i in range(
        start, start + (12 if built.agents[name].spec.kind == "quadrotor"
                        else 3))}
    other = next(i for i in range(x.size) if i not in plant_rows)
    x[other] = np.nan
    context.SetContinuousState(x)
    assert not _failed(check(context))


def test_a_multibody_quadrotor_is_watched_through_its_port():
    scenario = bearing_formation.load_scenario("uav-tracking")
    scenario = dataclasses.replace(scenario, agents=[
        dataclasses.replace(a, plant="multibody") for a in scenario.agents])
    built = build(scenario)
    assert monitor._state_offsets(built.diagram, built.agents) == {
        "uav": None}
    context = built.diagram.CreateDefaultContext()
    built.set_initial_conditions(context)
    check = monitor.attitude_monitor(built)
    assert not _failed(check(context))
    x = np.zeros(12)
    x[2], x[4] = 1.0, 1.5
    built.agents["uav"].plant.SetState(context, x)
    status = check(context)
    assert _failed(status) and "uav reached pitch 1.500" in status.message()
