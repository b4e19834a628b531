"""The README's embedding examples run as written."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _run_python_block(containing):
    blocks = [code for code in re.findall(r"```python\n(.*?)```",
                                          README.read_text(), re.S)
              if containing in code]
    assert len(blocks) == 1
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    return namespace


def test_api_example_adds_a_scenario_to_a_users_builder(capsys):
    namespace = _run_python_block("add_scenario")
    diagram, context = namespace["diagram"], namespace["context"]
    assert context.get_time() == 0.5
    station = namespace["station"]
    g = station.get_output_port().Eval(station.GetMyContextFromRoot(context))
    leader = namespace["ports"].agents["uav_leader"].pose
    p = leader.Eval(diagram.GetSubsystemByName("team_uav_leader")
                    .GetMyContextFromRoot(context))[:3]
    np.testing.assert_allclose(g, p / np.linalg.norm(p), atol=1e-12)
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == "500"
    assert "'uav_leader.pose'" in lines[2] and "'ugv_2.state'" in lines[2]


def test_embedding_example_runs_and_tracks():
    namespace = _run_python_block("make_quadrotor_tracking_controller")
    plant, context = namespace["plant"], namespace["context"]
    x = plant.GetMyContextFromRoot(context).get_continuous_state_vector() \
        .CopyToVector()
    # After 5 s the quadrotor is near the reference at z = 2 m.
    assert abs(x[2] - 2.0) < 0.1
    sensor = namespace["sensor"]
    g = sensor.get_output_port().Eval(sensor.GetMyContextFromRoot(context))
    np.testing.assert_allclose(np.linalg.norm(g), 1.0)
    np.testing.assert_allclose(g, x[:3] / np.linalg.norm(x[:3]))


def test_readme_starts_with_the_two_commands_and_ci_runs_the_test_one():
    text = README.read_text()
    commands = re.findall(r"```bash\n(.*?)```", text, re.S)[0]
    lines = [l for l in commands.splitlines() if l and not l.startswith("#")]
    assert "formation run" in lines[0]
    assert lines[1].endswith("python -m pytest -q")
    ci = (README.parent / ".ci" / "run").read_text()
    assert "\npython -m pytest -q\n" in ci
