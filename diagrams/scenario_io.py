"""Scenarios as YAML files: `load_scenario(path)` and `dump_scenario(s)`.

A file holds the fields of `bearing_formation.diagrams.scenario.Scenario`
(or, with ``type: formation``, of
`bearing_formation.diagrams.formation.FormationScenario`); each
agent's ``controller`` is a mapping with ``type: tracking | distance |
mpc`` and that controller's fields. A sensing edge is the follower's
controller: its ``leader`` and ``desired_bearing``. Errors are one line
starting with the key path of the bad value.
"""

import dataclasses
import math

import yaml

from bearing_formation.diagrams.yaml_files import read_yaml

from bearing_formation.diagrams.formation import FormationScenario
from bearing_formation.diagrams.scenario import (
    AgentSpec,
    DistanceFollowerSpec,
    FaultSpec,
    MpcSpec,
    NoiseSpec,
    ObstacleSpec,
    ReferenceSpec,
    Scenario,
    SimulatorSpec,
    TrackingSpec,
)

CONTROLLERS = {"tracking": TrackingSpec, "distance": DistanceFollowerSpec,
               "mpc": MpcSpec}


class ScenarioFileError(ValueError):
    """A scenario file that cannot be read; the message names the key."""


def _plain(value):
    """Tuples -> lists, recursively, so that YAML stays readable."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _inactive(obj):
    return obj.inactive_fields() if hasattr(obj, "inactive_fields") else {}


def _to_dict(obj):
    data = {}
    inactive = _inactive(obj)
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if value is None and field.default is None:
            continue  # not set: the file leaves the key out
        if field.name in inactive:
            continue  # has no effect here (and holds its default)
        if field.name == "obstacles" and not value:
            continue  # none: the file leaves the key out
        if dataclasses.is_dataclass(value):
            value = _to_dict(value)
        elif isinstance(value, (list, tuple)) and value and \
                dataclasses.is_dataclass(value[0]):
            value = [_to_dict(v) for v in value]
        data[field.name] = _plain(value)
    return data


def scenario_to_dict(scenario):
    data = _to_dict(scenario)
    if not data.get("faults", True):
        del data["faults"]  # no faults: the file has no `faults:` key
    if isinstance(scenario, FormationScenario):
        data = {"type": "formation", **data}
    return data


def dump_scenario(scenario):
    """The scenario as YAML text."""
    return yaml.safe_dump(scenario_to_dict(scenario), sort_keys=False,
                          default_flow_style=None, width=79)


def _build(cls, data, path, convert=None):
    """cls(**data) with unknown and missing keys reported by path."""
    if not isinstance(data, dict):
        raise ScenarioFileError(f"{path}: must be a mapping, got {data!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ScenarioFileError(f"{path}.{key}: unknown key (expected "
                                    f"one of {', '.join(sorted(names))})")
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING]
    for key in required:
        if key not in data:
            raise ScenarioFileError(f"{path}.{key}: missing")
    values = dict(data)
    for key, function in (convert or {}).items():
        if key in values:
            values[key] = function(values[key],
                                   f"{path}.{key}" if path else key)
    try:
        obj = cls(**values)
        for key, why in _inactive(obj).items():
            if key in data:
                raise ValueError(f"{path}.{key}: has no effect: {why}"
                                 if path else f"{key}: has no effect: {why}")
        return obj
    except ValueError as error:
        message = str(error)
        # Dataclass checks report paths relative to their own level.
        if path and not message.startswith(("agents", "noise", "reference",
                                             "simulator", "duration",
                                             "log_period", "faults",
                                             "obstacles")):
            message = f"{path}: {message}"
        raise ScenarioFileError(message) from None
    except TypeError as error:
        raise ScenarioFileError(f"{path}: {error}") from None


def _controller(data, path):
    if not isinstance(data, dict):
        raise ScenarioFileError(f"{path}: must be a mapping with a type")
    kind = data.get("type", "tracking")
    if kind not in CONTROLLERS:
        raise ScenarioFileError(f"{path}.type: must be one of "
                                f"{', '.join(CONTROLLERS)}; got {kind!r}")
    cls = CONTROLLERS[kind]
    values = dict(data)
    if kind == "mpc":
        weights = values.get("weights", {})
        if weights is None:
            values["weights"] = {}
    return _build(cls, values, path)


def _agents(data, path):
    if not isinstance(data, list) or not data:
        raise ScenarioFileError(f"{path}: must be a non-empty list of agents")
    agents = []
    for k, item in enumerate(data):
        item_path = f"{path}[{k}]"
        if isinstance(item, dict) and "position" not in item:
            raise ScenarioFileError(f"{item_path}.position: missing initial "
                                    "position")
        agents.append(_build(AgentSpec, item, item_path,
                             {"controller": _controller}))
    return agents


def _spec_list(data, path, what, build_item):
    """A top-level list of specs (`faults:`, `obstacles:`), each item built
    by build_item(item, item_path)."""
    if not isinstance(data, list):
        raise ScenarioFileError(f"{path}: must be a list of {what}")
    return [build_item(item, f"{path}[{k}]") for k, item in enumerate(data)]


def _fault(item, path):
    if isinstance(item, dict) and "type" not in item:
        raise ScenarioFileError(f"{path}.type: missing")
    return _build(FaultSpec, item, path)


def _obstacle(item, path):
    try:
        return _build(ObstacleSpec, item, path)
    except ScenarioFileError as error:
        message = str(error)
        # ObstacleSpec checks itself as `obstacle` before the scenario knows
        # its index.
        prefix = f"{path}: obstacle"
        if message.startswith(prefix):
            message = path + message[len(prefix):]
        raise ScenarioFileError(message) from None


def scenario_from_dict(data):
    if not isinstance(data, dict):
        raise ScenarioFileError("the file must hold a mapping of scenario "
                                "fields")
    data = dict(data)
    if data.pop("type", "team") == "formation":
        return _build(FormationScenario, data, "")
    return _build(Scenario, data, "", {
        "agents": _agents,
        "reference": lambda v, p: _build(ReferenceSpec, v, p),
        "noise": lambda v, p: _build(NoiseSpec, v, p),
        "simulator": lambda v, p: _build(SimulatorSpec, v, p),
        "faults": lambda v, p: _spec_list(v, p, "faults", _fault),
        "obstacles": lambda v, p: _spec_list(v, p, "obstacles", _obstacle),
    })


def load_scenario(path):
    """Reads a scenario file; ScenarioFileError (a ValueError) on any
    problem, naming the key path."""
    return scenario_from_dict(read_yaml(path, ScenarioFileError))


def equal_scenarios(a, b):
    """True when two scenarios describe the same runs (floats compared
    to 1e-12)."""
    def same(x, y):
        if isinstance(x, float) or isinstance(y, float):
            return math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-12)
        if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
            return len(x) == len(y) and all(map(same, x, y))
        if isinstance(x, dict) and isinstance(y, dict):
            return x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
        return x == y
    return same(scenario_to_dict(a), scenario_to_dict(b))
