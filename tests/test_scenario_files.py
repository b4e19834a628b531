import pathlib
import warnings

import numpy as np
import pytest

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.library import get_scenario, scenario_names
from bearing_formation.diagrams.metrics import summarize
from bearing_formation.diagrams.scenario_io import (
    ScenarioFileError,
    dump_scenario,
    equal_scenarios,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name", scenario_names())
def test_export_then_load_gives_the_same_scenario(name, tmp_path):
    path = tmp_path / f"{name}.yaml"
    path.write_text(dump_scenario(get_scenario(name)))
    assert equal_scenarios(load_scenario(path), get_scenario(name))
    # The shipped example files are those exports.
    assert equal_scenarios(load_scenario(EXAMPLES / "scenarios" /
                                         f"{name}.yaml"), get_scenario(name))


def test_running_an_export_reproduces_the_built_in_run(tmp_path, capsys):
    assert main(["export", "team-noise"]) == 0
    path = tmp_path / "team-noise.yaml"
    path.write_text(capsys.readouterr().out)
    runs = []
    for scenario in (get_scenario("team-noise"), load_scenario(path)):
        summary = summarize(build(scenario).simulate(0.2, seed=7))
        summary.pop("wall_time_s")
        summary.pop("mpc")
        runs.append(summary)
    assert runs[0] == runs[1]


def test_the_new_example_formations_load_and_start():
    six = load_scenario(EXAMPLES / "scenarios" / "six-agents.yaml")
    kinds = [a.kind for a in six.agents]
    assert kinds.count("quadrotor") == 3 and kinds.count("unicycle") == 3
    run = build(six).simulate(0.05)
    assert set(run.agents) == {a.name for a in six.agents}
    convoy = load_scenario(EXAMPLES / "scenarios" / "ugv-convoy.yaml")
    assert len(build(convoy).mpcs) == 2
    ground_leader = load_scenario(EXAMPLES / "scenarios" /
                                  "ugv-leads-uav.yaml")
    assert ground_leader.agent("ugv_leader").kind == "unicycle"
    assert ground_leader.agent("uav_follower").kind == "quadrotor"
    assert set(build(ground_leader).mpcs) == {"uav_follower",
                                              "ugv_follower"}


BASE = """
name: x
description: x
agents:
- name: uav_leader
  kind: quadrotor
  role: leader
  position: [0, 0, 1]
"""


FOLLOWER = ("- {{name: {}, kind: unicycle, role: follower, position: "
            "[0, 0, 0], controller: {{type: mpc, leader: {}}}}}\n")
QUAD_FOLLOWER = ("- {{name: f, kind: quadrotor, role: follower, position: "
                 "[0, 0, 1], controller: {{type: mpc, leader: uav_leader, "
                 "{}}}}}\n")


@pytest.mark.parametrize("text, message", [
    (BASE.replace("kind: quadrotor", "kind: boat"),
     "agents[0].kind: must be one of"),
    (BASE.replace("  position: [0, 0, 1]\n", ""),
     "agents[0].position: missing initial position"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: ghost}}\n",
     "agents[1].controller.leader: unknown agent 'ghost'"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: uav_leader, desired_bearing: [0, 0, 0]}}"
     "\n", "agents[1].controller.desired_bearing: must be nonzero"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: uav_leader, weights: {L: [1, -1, 1]}}}"
     "\n", "weights.L must be finite and non-negative"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: uav_leader, weights: {L: [1, 1]}}}"
     "\n", "weights.L must have 3 entries"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: teleport}}\n", "agents[1].controller.type"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: uav_leader,"
     " leader_velocity_noise: [1, -1, 0]}}\n",
     "agents[1].controller.leader_velocity_noise: must be non-negative"),
    (BASE + "- {name: f, kind: quadrotor, role: follower, position: [0, 0, 1],"
     " controller: {type: mpc, leader: uav_leader,"
     " leader_velocity_noise: [1, 1, 0]}}\n",
     "agents[1].controller.leader_velocity_noise: only a unicycle follower"),
    (BASE + "simulator: {integration_scheme: euler_forward}\n",
     "simulator.integration_scheme: must be one of"),
    (BASE + "simulator: {max_step_size: 0}\n",
     "simulator.max_step_size: must be positive"),
    (BASE + "simulator: {use_error_control: maybe}\n",
     "simulator.use_error_control: must be true or false, got 'maybe'"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: mpc, leader: uav_leader,"
     " leader_position_sigma: 0}}\n",
     "agents[1].controller.leader_position_sigma: must be positive"),
    (BASE + "colour: red\n", ".colour: unknown key"),
    # The sensing graph.
    ("name: x\ndescription: x\nagents:\n" + FOLLOWER.format("a", "b")
     + FOLLOWER.format("b", "a"),
     "agents: no leader: every agent is a follower"),
    (BASE + FOLLOWER.format("f1", "f2") + FOLLOWER.format("f2", "f1"),
     "agents[1].controller.leader: a cycle of leaders: f1 -> f2 -> f1"),
    (BASE + FOLLOWER.format("f", "f"),
     "agents[1].controller.leader: an agent cannot follow itself"),
    (BASE + BASE.split("agents:\n")[1],
     "agents[1].name: duplicate name 'uav_leader'"),
    (BASE + FOLLOWER.format("f", "uav_leader") + FOLLOWER.format("g", "h"),
     "agents[2].controller.leader: unknown agent 'h'"),
    # Keys that would not act.
    (BASE + QUAD_FOLLOWER.format("reverse_desired_bearing: [-1, 0, 0]"),
     "agents[1].controller.reverse_desired_bearing: only a unicycle "
     "follower's MPC has it; f is a quadrotor"),
    (BASE + QUAD_FOLLOWER.format("leader_velocity_filter: 0.5"),
     "agents[1].controller.leader_velocity_filter: only a unicycle"),
    (BASE + QUAD_FOLLOWER.format("leader_position_sigma: 0.01"),
     "agents[1].controller.leader_position_sigma: only a unicycle"),
    (BASE + "noise: {velocity: {uav_leader: [1, 0, 0]}}\n",
     "noise.velocity.uav_leader: only an MPC follower receives the leader's "
     "velocity; uav_leader is a leader with a tracking controller"),
    (BASE.replace("role: leader", "role: tracker")
     + "noise: {velocity: {uav_leader: [1, 0, 0]}}\n",
     "noise.velocity.uav_leader: only an MPC follower"),
    (BASE + "- {name: f, kind: unicycle, role: follower, position: [0, 0, 0],"
     " controller: {type: distance, leader: uav_leader}}\n"
     "noise: {velocity: {f: [1, 0, 0]}}\n",
     "noise.velocity.f: only an MPC follower receives the leader's velocity; "
     "f is a follower with a distance controller"),
    (BASE + "noise: {bearing: 0.01}\n",
     "noise.bearing: no MPC follower measures a bearing"),
    (BASE + "- {name: g, kind: unicycle, role: tracker, position: [0, 0, 0],"
     " velocity: [0.1, 0, 0]}\n",
     "agents[1].velocity: a unicycle starts at rest"),
    ("- just a list\n", "must hold a mapping"),
    ("name: [unclosed\n", "not valid YAML"),
])
def test_invalid_files_give_one_line_naming_the_key(text, message, tmp_path,
                                                    capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["run", str(path), "--duration", "0.01", "--out",
                 str(tmp_path / "out"), "--quiet", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert message in err


def test_built_in_scenarios_load_and_build_without_warnings():
    for name in scenario_names():
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            build(get_scenario(name))


def test_a_user_file_with_a_non_unit_bearing_warns_naming_the_key(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(BASE + FOLLOWER.format("f", "uav_leader").replace(
        "leader: uav_leader", "leader: uav_leader, "
        "desired_bearing: [0.6, 0.6, 0.52]"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scenario = load_scenario(path)
        build(scenario)
    assert [str(w.message) for w in caught] == [
        "agents[1].controller.desired_bearing: desired bearing "
        "[0.6, 0.6, 0.52] has norm 0.995188; normalised"]
    np.testing.assert_allclose(np.linalg.norm(
        scenario.agent("f").controller.desired_bearing), 1.0, rtol=1e-15)


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(ScenarioFileError, match="cannot read"):
        load_scenario(tmp_path / "none.yaml")
    with pytest.raises(ScenarioFileError, match="must hold a mapping"):
        scenario_from_dict([1, 2])


@pytest.mark.slow
def test_six_agent_formation_converges_over_50_s():
    scenario = load_scenario(EXAMPLES / "scenarios" / "six-agents.yaml")
    summary = summarize(build(scenario).simulate())
    for edge in summary["edges"]:
        kind = summary["agents"][edge["from"]]["kind"]
        limit = 0.01 if kind == "quadrotor" else 0.02
        assert edge["bearing_error"]["final"] < limit, edge["from"]
        if kind == "unicycle":
            assert edge["bearing_error"]["max_after_20s"] < 0.02, edge["from"]
    assert all(s["failures"] == 0 for s in summary["mpc"].values())
    assert summary["min_separation_m"] > 0.05
    # The quadrotor followers plan within the rotor limits (issue 10).
    for name in ("uav_left", "uav_right"):
        assert summary["agents"][name]["rotor_clip_fraction"] < 0.01, name


def _edges_by_follower(summary):
    return {edge["from"]: edge for edge in summary["edges"]}


@pytest.mark.slow
def test_ugv_convoy_holds_both_bearings_over_50_s():
    # Ground leader: g*_z = 0 leaves the range free; the bearings settle in
    # about 2 s (measured 1.86 s, max after 20 s 5e-4, final 4e-6).
    scenario = load_scenario(EXAMPLES / "scenarios" / "ugv-convoy.yaml")
    summary = summarize(build(scenario).simulate())
    assert summary["duration_s"] == pytest.approx(50.0)
    edges = _edges_by_follower(summary)
    for name in ("ugv_left", "ugv_right"):
        error = edges[name]["bearing_error"]
        assert error["max_after_20s"] < 0.005, name
        assert error["final"] < 1e-4, name
        assert error["settling_time_s"] <= 5.0, name
        assert summary["agents"][name]["actuator_peak"] <= 20.0 + 1e-9
    assert all(s["failures"] == 0 for s in summary["mpc"].values())
    assert summary["min_separation_m"] > 0.3


@pytest.mark.slow
def test_ugv_leads_uav_runs_its_full_duration_and_both_followers_converge():
    # Measured: ugv_follower max after 20 s 4e-4, final 4e-6; the
    # quadrotor (a level, hovering leader assumed) final 0.029.
    scenario = load_scenario(EXAMPLES / "scenarios" / "ugv-leads-uav.yaml")
    summary = summarize(build(scenario).simulate())
    assert summary["duration_s"] == pytest.approx(50.0)
    edges = _edges_by_follower(summary)
    ugv = edges["ugv_follower"]["bearing_error"]
    assert ugv["max_after_20s"] < 0.005
    assert ugv["final"] < 1e-4
    assert summary["agents"]["ugv_follower"]["actuator_peak"] <= 20.0 + 1e-9
    assert edges["uav_follower"]["bearing_error"]["final"] < 0.1
    assert summary["agents"]["uav_follower"]["actuator_peak"] <= 1100 + 1e-9
    assert all(s["failures"] == 0 for s in summary["mpc"].values())
    assert summary["min_separation_m"] > 0.3


def test_scenario_files_read_exponent_numbers_as_numbers(tmp_path):
    # YAML 1.1 reads 5.0e4 as a string; our files mean a number.
    text = dump_scenario(get_scenario("uav-uav"))
    assert "    weights: {}\n" in text
    path = tmp_path / "s.yaml"
    path.write_text(text.replace("    weights: {}\n",
                                 "    weights: {G: 5.0e4, F: 1e1}\n"))
    follower = load_scenario(path).agent("uav_follower").controller
    assert follower.weights == {"G": 5.0e4, "F": 10.0}


@pytest.mark.parametrize("keys, default, message", [
    (("agents", 1, "controller", "nominal_distance"), 1.0,
     r"agents\[1\].controller.nominal_distance: has no effect: distance: "
     "true"),
    (("noise", "period"), 0.001, "noise.period: has no effect: no noise"),
    (("simulator", "accuracy"), 1e-4,
     "simulator.accuracy: has no effect: runge_kutta3 at fixed steps"),
])
def test_a_key_that_would_not_act_is_rejected(keys, default, message):
    data = scenario_to_dict(get_scenario("uav-uav"))
    node = data
    for key in keys[:-1]:
        node = node[key]
    # Exports leave such keys out ...
    assert keys[-1] not in node
    # ... and a file that sets one, even to its default, is told so.
    for value in (2.5 * default, default):
        node[keys[-1]] = value
        with pytest.raises(ScenarioFileError, match=message):
            scenario_from_dict(data)


def test_keys_that_act_are_kept_and_round_trip():
    scenario = get_scenario("team-noise")  # noise on: its period acts
    data = scenario_to_dict(scenario)
    assert "period" in data["noise"]
    estimated = get_scenario("team").with_mpc_settings(distance="estimated")
    data = scenario_to_dict(estimated)
    assert all("nominal_distance" in a["controller"] for a in data["agents"]
               if a["controller"].get("type") == "mpc")
    assert equal_scenarios(scenario_from_dict(data), estimated)
    # The command line's --distance true resets a nominal distance it makes
    # inert instead of failing.
    nominal = estimated.with_mpc_settings(distance="nominal",
                                          nominal_distance=0.5)
    back = nominal.with_mpc_settings(distance="true")
    assert all(a.controller.nominal_distance == 1.0 for a in back.agents
               if a.role == "follower")
