"""The README's embedding example runs as written."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_embedding_example_runs_and_tracks():
    code = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[0]
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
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
