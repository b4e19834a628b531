"""The public API: load_scenario, add_scenario into a caller's builder,
build_diagram run by Drake alone; the command line goes through it."""

import numpy as np
import pytest
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

import bearing_formation
from bearing_formation.diagrams import build as build_module
from bearing_formation.diagrams import library
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.scenario_io import dump_scenario
from bearing_formation.systems.bearing import BearingSensor


def _simulate(diagram, scenario, duration, seed=None):
    """Drake alone: a Simulator with the scenario's settings."""
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator.config(), simulator)
    context = simulator.get_mutable_context()
    if seed is not None:
        diagram.SetRandomContext(context, RandomGenerator(seed))
    simulator.Initialize()
    simulator.AdvanceTo(duration)
    return context


def _output_sizes(diagram):
    return {diagram.get_output_port(i).get_name():
            diagram.get_output_port(i).size()
            for i in range(diagram.num_output_ports())}


def test_load_scenario_takes_a_built_in_name_or_a_file(tmp_path):
    team = bearing_formation.load_scenario("team")
    assert [a.name for a in team.agents] == [
        "uav_leader", "uav_follower", "ugv_1", "ugv_2"]
    path = tmp_path / "mine.yaml"
    path.write_text(dump_scenario(team.replace(name="mine")))
    assert bearing_formation.load_scenario(path).name == "mine"
    assert bearing_formation.load_scenario(str(path)).agents == team.agents
    with pytest.raises(ValueError, match="unknown scenario 'teem'; known: "):
        bearing_formation.load_scenario("teem")


def test_build_diagram_exports_pose_and_state_of_every_agent():
    diagram = bearing_formation.build_diagram(
        bearing_formation.load_scenario("team"))
    assert diagram.get_name() == "team"
    assert _output_sizes(diagram) == {
        "uav_leader.pose": 4, "uav_leader.state": 12,
        "uav_follower.pose": 4, "uav_follower.state": 12,
        "ugv_1.pose": 4, "ugv_1.state": 3, "ugv_2.pose": 4, "ugv_2.state": 3}
    assert diagram.num_input_ports() == 0
    formation = bearing_formation.build_diagram(
        bearing_formation.load_scenario("bearing-leaderless"))
    # Planar points: pose [x, y, 0, 0], state [x, y].
    assert _output_sizes(formation) == {
        f"agent_{i}.{port}": 4 if port == "pose" else 2
        for i in range(4) for port in ("pose", "state")}


def test_a_new_context_starts_from_the_scenario_initial_state():
    scenario = bearing_formation.load_scenario("team")
    diagram = bearing_formation.build_diagram(scenario)
    context = diagram.CreateDefaultContext()
    np.testing.assert_array_equal(
        diagram.GetOutputPort("uav_follower.state").Eval(context),
        [-0.15, 0.0, 1.04, 0, 0, 0, 0.1, 0.0, -0.46, 0, 0, 0])
    np.testing.assert_array_equal(
        diagram.GetOutputPort("ugv_2.pose").Eval(context), [0.3, 0, 0, 0])
    leaderless = bearing_formation.load_scenario("bearing-leaderless")
    formation = bearing_formation.build_diagram(leaderless)
    context = formation.CreateDefaultContext()
    np.testing.assert_array_equal(
        formation.GetOutputPort("agent_1.pose").Eval(context),
        list(leaderless.initial[1]) + [0.0, 0.0])


@pytest.mark.parametrize("name", ["team", "team-noise"])
def test_drake_alone_runs_a_built_diagram_like_formation_run(name):
    # No call of ours between Simulator(diagram) and AdvanceTo: the first
    # run of a new diagram is the one `simulate` (which resets the MPCs
    # first) gives, bit for bit, for the same seed.
    scenario = bearing_formation.load_scenario(name)
    diagram = bearing_formation.build_diagram(scenario)
    context = _simulate(diagram, scenario, 0.2, seed=3)
    run = build_module.build(scenario).simulate(0.2, seed=3)
    for agent in scenario.agents:
        log = run.agents[agent.name]
        assert log.times[-1] == pytest.approx(0.2)
        np.testing.assert_array_equal(
            diagram.GetOutputPort(f"{agent.name}.pose").Eval(context),
            log.pose[:, -1])


def test_add_scenario_into_a_builder_that_already_holds_systems():
    scenario = bearing_formation.load_scenario("uav-ugv")
    builder = DiagramBuilder()
    # The user's own systems, one named like an agent of the scenario.
    builder.AddNamedSystem("ugv_1", ConstantVectorSource([0.0, 0.0, 0.0, 0.0]))
    base = builder.AddNamedSystem(
        "base", BearingSensor(observer="base", neighbors=("uav",)))
    with pytest.raises(ValueError, match="already holds a system named "
                       "'ugv_1'; pass prefix="):
        bearing_formation.add_scenario(builder, scenario)
    ports = bearing_formation.add_scenario(builder, scenario,
                                           prefix="team_")
    assert isinstance(ports, bearing_formation.ScenarioPorts)
    assert set(ports.agents) == {"uav_leader", "ugv_1"}
    assert set(ports.mpcs) == {"ugv_1"}
    names = {system.get_name() for system in builder.GetSystems()}
    assert {"team_uav_leader", "team_ugv_1", "team_reference"} <= names
    # Each agent is one subdiagram holding its controller: the MPC too.
    assert ports.mpcs["ugv_1"].get_name() == "team_ugv_1_mpc"
    assert ports.mpcs["ugv_1"] in builder.GetSubsystemByName(
        "team_ugv_1").GetSystems()
    builder.Connect(builder.GetSystems()[0].get_output_port(),
                    base.GetInputPort("observer_pose"))
    builder.Connect(ports.agents["uav_leader"].pose,
                    base.GetInputPort("neighbor_pose_0"))
    builder.ExportOutput(ports.agents["ugv_1"].pose, "ground_pose")
    diagram = builder.Build()
    context = _simulate(diagram, scenario, 0.1)
    # The leader flew on from (0, 0, 1) at 0.1 m/s; the base at the origin
    # sees it along the unit vector to it.
    p = ports.agents["uav_leader"].pose.Eval(
        diagram.GetSubsystemByName("team_uav_leader")
        .GetMyContextFromRoot(context))[:3]
    assert p[0] == pytest.approx(0.01, abs=2e-3)
    g = base.get_output_port().Eval(base.GetMyContextFromRoot(context))
    np.testing.assert_allclose(g, p / np.linalg.norm(p), atol=1e-12)
    # One MPC step every 1 ms from t = 0 (the one due at 0.1 s comes next).
    mpc = ports.mpcs["ugv_1"]
    assert mpc.statistics(mpc.GetMyContextFromRoot(context))["solves"] == 100
    assert mpc.GetOutputPort("solver_statistics").Eval(
        mpc.GetMyContextFromRoot(context))[0] == 100
    x, y, z, heading = diagram.GetOutputPort("ground_pose").Eval(context)
    assert z == 0.0 and (x, y) != (-0.3, 0.0)


def test_two_scenarios_side_by_side_in_one_builder():
    builder = DiagramBuilder()
    a = bearing_formation.add_scenario(
        builder, bearing_formation.load_scenario("ugv-tracking"), prefix="a_")
    b = bearing_formation.add_scenario(
        builder, bearing_formation.load_scenario("bearing-leaderless"),
        prefix="b_")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    assert a.agents["ugv"].pose.size() == 4
    assert b.agents["agent_0"].pose.size() == 4
    assert diagram.GetSubsystemByName("a_ugv").GetMyContextFromRoot(context)


def test_add_scenario_rejects_bad_arguments_by_name():
    team = bearing_formation.load_scenario("team")
    with pytest.raises(ValueError, match="not a scenario: 'team'"):
        bearing_formation.add_scenario(DiagramBuilder(), "team")
    with pytest.raises(ValueError, match="prefix must be a string, got 3"):
        bearing_formation.add_scenario(DiagramBuilder(), team, prefix=3)
    with pytest.raises(ValueError, match="log_period must be positive, "
                       "got 0"):
        bearing_formation.add_scenario(DiagramBuilder(), team, log_period=0)


def test_the_command_line_goes_through_the_api(tmp_path, monkeypatch):
    calls = []
    for module, name in ((library, "load_scenario"),
                         (build_module, "add_scenario")):
        original = getattr(module, name)

        def spy(*args, _original=original, _name=name, **kwargs):
            calls.append(_name)
            return _original(*args, **kwargs)
        monkeypatch.setattr(module, name, spy)
    assert main(["run", "ugv-tracking", "--duration", "0.05", "--out",
                 str(tmp_path), "--quiet", "--no-plots"]) == 0
    assert calls == ["load_scenario", "add_scenario"]
