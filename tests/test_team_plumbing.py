"""The team's plumbing that stands in for Python ports: one logger per
agent (its rows the AgentLog's fields) and the quadrotor chain's
`applied_wrench` from a MatrixGain (the plant's own port's values)."""

import numpy as np
import pytest
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from bearing_formation.diagrams.build import (
    LOGGED_SIGNALS,
    add_scenario,
    build,
)
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.systems.quadrotor import QuadrotorParams, make_quadrotor


@pytest.fixture(scope="module")
def team_run():
    built = build(get_scenario("team"))
    return built, built.simulate(0.05)


def test_each_agent_has_one_logger_whose_rows_are_its_signals(team_run):
    built, run = team_run
    for name, handles in built.agents.items():
        inside = [s.get_name() for s in handles.system.GetSystems()]
        assert [n for n in inside if n.endswith("logger")] == \
            [f"{name}_logger"]
        rows = handles.log_rows
        assert list(rows) == list(LOGGED_SIGNALS)
        sizes = [rows[key].stop - rows[key].start for key in LOGGED_SIGNALS]
        assert sizes == [4, 4, 2 if handles.spec.kind == "unicycle" else 4,
                         2 if handles.spec.kind == "unicycle" else 4]
        assert rows["pose"].start == 0 and all(
            rows[a].stop == rows[b].start
            for a, b in zip(LOGGED_SIGNALS, LOGGED_SIGNALS[1:]))
        log = run.agents[name]
        assert log.times.size == 6  # every 10 ms from 0 to 0.05 s
        for key in LOGGED_SIGNALS:
            assert getattr(log, key).shape == (sizes[LOGGED_SIGNALS.index(
                key)], log.times.size)


def test_logged_rows_are_the_ports_values_at_the_last_sample(team_run):
    built, run = team_run
    simulator = Simulator(built.diagram)
    ApplySimulatorConfig(built.scenario.simulator.config(), simulator)
    context = simulator.get_mutable_context()
    built.set_initial_conditions(context)
    simulator.Initialize()
    simulator.AdvanceTo(0.05)
    for name, handles in built.agents.items():
        chain = handles.system
        sub = chain.GetMyContextFromRoot(context)
        log = run.agents[name]
        np.testing.assert_array_equal(
            log.pose[:, -1], chain.GetOutputPort("pose").Eval(sub))
        np.testing.assert_array_equal(
            log.velocity[:, -1], chain.GetOutputPort("velocity").Eval(sub))
        np.testing.assert_array_equal(
            log.command[:, -1], handles.command_output.Eval(
                handles.command_output.get_system().GetMyContextFromRoot(
                    context)))
        if handles.spec.kind == "quadrotor":  # logged squared, read as speeds
            squared = chain.GetOutputPort("rotor_speeds_squared").Eval(sub)
            np.testing.assert_array_equal(
                log.actuator[:, -1], np.sqrt(np.maximum(squared, 0.0)))
        else:
            np.testing.assert_array_equal(
                log.actuator[:, -1],
                chain.GetOutputPort("wheel_speeds").Eval(sub))


def test_no_logger_without_a_log_period():
    builder = DiagramBuilder()
    ports = add_scenario(builder, get_scenario("team"))
    for handles in ports.handles.agents.values():
        assert handles.logger is None and handles.log_rows is None


@pytest.mark.parametrize("faults", [{}, {"rotor_efficiency": [(1, 0.7, 0.0)]}])
def test_chain_applied_wrench_is_the_plants(faults):
    params = QuadrotorParams()
    chain = make_quadrotor(params, **faults)
    plant = chain.GetSubsystemByName("plant")
    context = chain.CreateDefaultContext()
    rng = np.random.default_rng(3)
    for _ in range(5):
        wrench = np.array([*rng.uniform(-0.5, 0.5, 3),
                           rng.uniform(6.0, 25.0)])
        chain.GetInputPort("wrench").FixValue(context, wrench)
        ours = chain.GetOutputPort("applied_wrench").Eval(context)
        theirs = plant.GetOutputPort("applied_wrench").Eval(
            plant.GetMyContextFromRoot(context))
        np.testing.assert_allclose(ours, theirs, rtol=1e-14, atol=1e-14)
    if faults:  # what reaches the plant: the worn rotor's share is less
        rotors = chain.GetOutputPort("rotor_speeds_squared").Eval(context)
        unworn = params.force_matrix() @ rotors
        assert ours[3] < unworn[0]
