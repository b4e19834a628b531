"""Property-based: a mutated scenario file runs, or is rejected with one
line and exit code 2 (or stopped with one line and exit code 3), never a
traceback. Seeds: `formation export` of built-in scenarios."""

import copy

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.scenario_io import dump_scenario

SEEDS = {name: yaml.safe_load(dump_scenario(get_scenario(name)))
         for name in ("uav-ugv", "team-faults", "ugv-distance-lf")}

BAD_VALUES = [None, "many", True, float("nan"), float("inf"), -float("inf"),
              0, -1, 1e9, [], {}, [1.0, 2.0], {"colour": 1}, "ugv_9"]


def _paths(data, prefix=()):
    """Every key path of a nested dict/list."""
    yield prefix
    if isinstance(data, dict):
        for key, value in data.items():
            yield from _paths(value, prefix + (key,))
    elif isinstance(data, list):
        for k, value in enumerate(data):
            yield from _paths(value, prefix + (k,))


def _mutate(data, path, action, value):
    data = copy.deepcopy(data)
    if not path:
        return value if action == "replace" else data
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    key = path[-1]
    if action == "delete":
        del parent[key]
    elif action == "unknown" and isinstance(parent, dict):
        parent["no_such_key"] = value
    else:
        parent[key] = value
    return data


@st.composite
def mutated_files(draw):
    name = draw(st.sampled_from(sorted(SEEDS)))
    data = SEEDS[name]
    paths = list(_paths(data))
    path = draw(st.sampled_from(paths))
    action = draw(st.sampled_from(["replace", "delete", "unknown"]))
    if not path and action == "delete":
        action = "replace"
    value = draw(st.sampled_from(BAD_VALUES))
    return _mutate(data, path, action, value)


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture,
                                 HealthCheck.too_slow])
@given(data=mutated_files())
def test_a_mutated_scenario_file_runs_or_is_rejected_in_one_line(
        data, tmp_path, capsys):
    path = tmp_path / "mutated.yaml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True))
    code = main(["run", str(path), "--duration", "0.002", "--quiet",
                 "--no-plots", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code in (0, 2, 3), err
    if code:
        assert len(err.splitlines()) == 1, err
        assert err.startswith(("formation: error: ", "formation: stopped: "))
    else:
        assert "Traceback" not in err


def test_a_team_of_followers_only_is_rejected_in_one_line(tmp_path, capsys):
    data = copy.deepcopy(SEEDS["uav-ugv"])
    data["agents"][0]["role"] = "follower"
    data["agents"][0]["controller"] = {"type": "mpc", "leader": "ugv_1"}
    path = tmp_path / "followers.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--duration", "0.002", "--quiet",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
