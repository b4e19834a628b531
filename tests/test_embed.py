"""The agents in a caller's SceneGraph and in a shared MultibodyPlant:
`add_scenario(scene_graph=, plant=)`, `plant: multibody` in scenario files
and `formation run --plant multibody`."""

import numpy as np
import pytest
from pydrake.geometry import Role, SceneGraph
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder

import bearing_formation
from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.metrics import _bearings
from bearing_formation.diagrams.scenario_io import (
    dump_scenario,
    scenario_from_dict,
    scenario_to_dict,
)


def _team(plant=None):
    team = bearing_formation.load_scenario("team")
    return team if plant is None else team.with_quadrotor_plant(plant)


@pytest.mark.parametrize("plant", ["analytic", "multibody"])
def test_add_scenario_registers_every_agent_in_the_callers_scene_graph(
        plant):
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    ports = bearing_formation.add_scenario(
        builder, _team(plant), prefix="t_", scene_graph=scene_graph)
    assert ports.scene_graph is scene_graph
    assert (ports.multibody_plant is None) == (plant == "analytic")
    diagram = builder.Build()
    inspector = scene_graph.model_inspector()
    owners = {}
    for g in inspector.GetAllGeometryIds(Role.kIllustration):
        frame = inspector.GetName(inspector.GetFrameId(g))
        owners.setdefault(frame.split("::")[0], []).append(g)
    # Analytic agents: frame 't_ugv_1::body'; multibody: model instance
    # 't_uav_leader', body frame 't_uav_leader::body'.
    for name in ("uav_leader", "uav_follower", "ugv_1", "ugv_2"):
        assert len(owners.get("t_" + name, ())) >= 4, (name, owners.keys())
    # Posed every step from the agent's state: the leader's body frame
    # sits at its initial position in a new context.
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(
        scene_graph.GetMyContextFromRoot(context))
    leader = owners["t_uav_leader"][0]
    X_WF = query.GetPoseInWorld(inspector.GetFrameId(leader))
    np.testing.assert_allclose(X_WF.translation(), [0.0, 0.0, 1.0],
                               atol=1e-12)


def test_multibody_quadrotors_share_one_plant_with_default_poses():
    diagram = bearing_formation.build_diagram(_team("multibody"))
    context = diagram.CreateDefaultContext()
    state = diagram.GetOutputPort("uav_follower.state").Eval(context)
    # The default pose is the scenario's; a MultibodyPlant has no default
    # velocity (ScenarioPorts.set_initial_state writes it).
    np.testing.assert_allclose(state[:6], [-0.15, 0, 1.04, 0, 0, 0],
                               atol=1e-12)
    plants = [s for s in diagram.GetSystems()
              if s.get_name() == "multibody_plant"]
    assert len(plants) == 1 and plants[0].num_model_instances() == 4


def test_team_on_both_quadrotor_plants_agrees_over_a_short_run():
    runs = {plant: build(_team(plant)).simulate(0.3)
            for plant in ("analytic", "multibody")}
    for name in ("uav_leader", "uav_follower", "ugv_1"):
        a, m = (runs[p].agents[name].pose for p in runs)
        np.testing.assert_allclose(m[:3], a[:3], atol=1e-7)
    assert runs["multibody"].mpc_stats["uav_follower"]["failures"] == 0


def test_set_initial_state_gives_the_multibody_follower_its_velocity():
    builder = DiagramBuilder()
    ports = bearing_formation.add_scenario(builder, _team("multibody"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    ports.set_initial_state(context)
    port = ports.agents["uav_follower"].state
    state = port.Eval(port.get_system().GetMyContextFromRoot(context))
    np.testing.assert_allclose(state[6:9], [0.1, 0.0, -0.46], atol=1e-12)


def test_plant_key_is_checked_with_its_key_path():
    data = scenario_to_dict(_team())
    data["agents"][2]["plant"] = "multibody"
    with pytest.raises(ValueError, match=r"agents\[2\]\.plant: only a "
                       r"quadrotor"):
        scenario_from_dict(data)
    data["agents"][2].pop("plant")
    data["agents"][0]["plant"] = "rigid"
    with pytest.raises(ValueError, match=r"agents\[0\]\.plant: must be one "
                       r"of analytic, multibody; got 'rigid'"):
        scenario_from_dict(data)


def test_plant_key_is_exported_only_when_set():
    assert "plant" not in dump_scenario(_team())
    text = dump_scenario(_team("multibody"))
    assert text.count("plant: multibody") == 2
    data = scenario_to_dict(_team("multibody"))
    assert dump_scenario(scenario_from_dict(data)) == text


def test_cli_plant_flag(tmp_path, capsys):
    assert main(["run", "ugv-ugv", "--plant", "multibody", "--duration",
                 "0.1", "--out", str(tmp_path), "--no-plots",
                 "--quiet"]) == 2
    assert "--plant" in capsys.readouterr().err
    assert main(["run", "uav-tracking", "--realtime", "--duration", "0.1",
                 "--out", str(tmp_path), "--quiet"]) == 2
    assert "--meshcat" in capsys.readouterr().err
    for flag in (["--meshcat"], ["--plant", "multibody"]):
        assert main(["run", "bearing-leaderless", *flag, "--duration", "0.1",
                     "--out", str(tmp_path), "--quiet"]) == 2
        error = capsys.readouterr().err
        assert flag[0] in error and len(error.strip().splitlines()) == 1
    assert main(["run", "team", "--plant", "multibody", "--duration", "0.2",
                 "--out", str(tmp_path), "--no-plots", "--quiet"]) == 0


def test_meshcat_flag_prints_the_url_and_runs(tmp_path, capsys):
    assert main(["run", "uav-ugv", "--meshcat", "--duration", "0.1",
                 "--out", str(tmp_path), "--no-plots", "--quiet"]) == 0
    assert "meshcat: http://" in capsys.readouterr().out


def _bearing_error_at(run, observer, target, desired, t):
    a, b = run.agents[observer], run.agents[target]
    i = int(np.searchsorted(a.times, t - 1e-9))
    g = _bearings(a.pose[:, i:i + 1], b.pose[:, i:i + 1])[:, 0]
    g_star = np.asarray(desired) / np.linalg.norm(desired)
    return float(np.linalg.norm(g_star - g))


@pytest.mark.slow
def test_uav_uav_on_the_multibody_plant_matches_the_analytic_over_50_s():
    scenario = bearing_formation.load_scenario("uav-uav")
    desired = scenario.agent("uav_follower").controller.desired_bearing
    errors = {}
    for plant in ("analytic", "multibody"):
        run = build(scenario.with_quadrotor_plant(plant)).simulate(50.0)
        errors[plant] = [_bearing_error_at(run, "uav_follower",
                                           "uav_leader", desired, t)
                         for t in (10.0, 50.0)]
        assert run.mpc_stats["uav_follower"]["failures"] == 0
    print("bearing error at 10 s and 50 s:", errors)
    np.testing.assert_allclose(errors["multibody"], errors["analytic"],
                               atol=1e-3)


def _load_example():
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).parents[1] / "examples" / \
        "embed_in_multibody.py"
    spec = importlib.util.spec_from_file_location("embed_in_multibody", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("plant", ["analytic", "multibody"])
def test_embed_example_puts_every_agent_in_the_users_scene_graph(
        tmp_path, plant):
    example = _load_example()
    summary, diagram, scene_graph = example.embed_team(
        duration=0.2, out=str(tmp_path), plant_kind=plant)
    inspector = scene_graph.model_inspector()
    names = {inspector.GetName(g) for g in inspector.GetAllGeometryIds()}
    assert set(example.BOXES) | {"ground"} <= names
    for agent in ("uav_leader", "uav_follower", "ugv_1", "ugv_2"):
        mine = [n for n in names if n.startswith(agent + "::")]
        assert len(mine) >= 4, (agent, sorted(names))
    # One SceneGraph, one plant: the user's (the quadrotors joined it).
    graphs = [s for s in diagram.GetSystems()
              if type(s).__name__.startswith("SceneGraph")]
    plants = [s for s in diagram.GetSystems()
              if type(s).__name__.startswith("MultibodyPlant")]
    assert len(graphs) == 1 and len(plants) == 1
    if plant == "multibody":
        assert plants[0].HasModelInstanceNamed("uav_leader")
    assert (tmp_path / "animation.html").stat().st_size > 100000
    assert summary["final_positions"]["uav_leader"][2] > 1.0


def test_team_diagram_has_one_subdiagram_per_agent():
    team = bearing_formation.build_diagram(_team())
    assert sorted(s.get_name() for s in team.GetSystems()) == [
        "reference", "uav_follower", "uav_leader", "ugv_1", "ugv_2"]
    follower = team.GetSubsystemByName("uav_follower")
    inside = {s.get_name() for s in follower.GetSystems()}
    # Its sensor, MPC, message builders and loggers are inside it.
    assert {"uav_follower_mpc", "uav_follower_bearing_sensor",
            "uav_follower_leader_message",
            "uav_follower_logger"} <= inside
    # The links between agents are inputs named after what they carry.
    inputs = {follower.get_input_port(k).get_name()
              for k in range(follower.num_input_ports())}
    assert inputs == {"uav_leader.state", "uav_leader.applied_wrench",
                      "uav_leader.pose"}
    shallow = team.GetGraphvizString(max_depth=1)
    deep = team.GetGraphvizString(max_depth=2)
    assert "uav_follower_mpc" not in shallow and "uav_follower_mpc" in deep


def test_graph_command_draws_the_agents_at_depth_1(tmp_path):
    out = tmp_path / "team.dot"
    assert main(["graph", "team", "--depth", "1", "--out", str(out),
                 "--quiet"]) == 0
    text = out.read_text()
    assert text.count("name=") == 1 + 5  # the team and its five systems
    for name in ("reference", "uav_leader", "uav_follower", "ugv_1",
                 "ugv_2"):
        assert f"name={name}<" in text or f"name={name}" in text


@pytest.mark.parametrize("kwargs, message", [
    ({"scene_graph": "scene"}, "scene_graph must be a SceneGraph, True or "
     "None, got 'scene'"),
    ({"plant": object()}, "plant must be a MultibodyPlant not yet "
     "finalized, got <object"),
    ({"plant": MultibodyPlant(0.0)},
     "plant= given but no agent is 'plant: multibody'"),
])
def test_add_scenario_rejects_bad_scene_graph_and_plant(kwargs, message):
    with pytest.raises(ValueError, match=message):
        bearing_formation.add_scenario(DiagramBuilder(), _team(), **kwargs)


def test_add_scenario_rejects_a_finalized_plant():
    plant = MultibodyPlant(0.0)
    plant.Finalize()
    with pytest.raises(ValueError, match="not yet finalized"):
        bearing_formation.add_scenario(DiagramBuilder(), _team("multibody"),
                                       plant=plant)


def test_animate_and_graph_with_the_multibody_plant(tmp_path):
    assert main(["run", "uav-uav", "--plant", "multibody", "--duration",
                 "0.2", "--out", str(tmp_path), "--no-plots", "--animate",
                 "--quiet"]) == 0
    assert (tmp_path / "animation.html").stat().st_size > 100000
    dot = tmp_path / "g.dot"
    assert main(["graph", "uav-uav", "--plant", "multibody", "--out",
                 str(dot), "--quiet"]) == 0
    assert "multibody_plant" in dot.read_text()


@pytest.mark.slow
def test_team_on_the_multibody_plant_meets_its_targets_over_50_s():
    summary = build(_team("multibody")).simulate().summary()
    uav = next(e for e in summary["edges"] if e["from"] == "uav_follower")
    assert uav["bearing_error"]["final"] < 0.01
    assert uav["bearing_error"]["max_after_20s"] < 0.05
    assert uav["velocity_error_mps"]["max_after_20s"] < 0.02
    for name in ("ugv_1", "ugv_2"):
        edge = next(e for e in summary["edges"] if e["from"] == name)
        assert edge["bearing_error"]["final"] < 0.05
    assert all(m["failures"] == 0 for m in summary["mpc"].values())
    print("team --plant multibody, 50 s:",
          {e["from"]: e["bearing_error"]["final"] for e in summary["edges"]})


def test_drawing_in_meshcat_leaves_the_run_unchanged():
    from pydrake.geometry import Meshcat
    plain = build(_team()).simulate(0.3).summary()
    drawn = build(_team(), meshcat=Meshcat()).simulate(0.3, record=True)
    drawn = drawn.summary()
    for summary in (plain, drawn):
        summary.pop("wall_time_s")
        summary.pop("mpc")
    assert drawn == plain


def test_two_multibody_teams_in_one_builder_with_prefixes():
    builder = DiagramBuilder()
    builder.AddNamedSystem("scene_graph", SceneGraph())
    with pytest.raises(ValueError, match="'scene_graph'; pass prefix="):
        bearing_formation.add_scenario(builder, _team(), scene_graph=True)
    for prefix in ("a_", "b_"):
        bearing_formation.add_scenario(builder, _team("multibody"),
                                       prefix=prefix, scene_graph=True)
    diagram = builder.Build()
    names = {s.get_name() for s in diagram.GetSystems()}
    assert {"a_multibody_plant", "b_multibody_plant", "a_scene_graph",
            "a_quadrotor_spatial_forces", "b_uav_leader"} <= names
