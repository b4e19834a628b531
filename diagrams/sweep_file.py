"""Sweep files: what `formation sweep` runs.

A sweep file names a base scenario, a duration, the seeds, and what varies:
a grid and/or random samples over scenario key paths (the paths of the
scenario's error messages, ``agents[1].controller.weights.G``) and uniform
perturbations of agents' initial positions. `load_sweep` reads and checks
one (`SweepFileError`, a ValueError whose message starts with the key path
of the bad value); `plan_runs` expands it into `RunTask`s, one per run.

A parameter point is one combination of the grid and one random sample;
every point runs once per seed. A run's perturbation of the initial
positions is drawn from its seed alone, so that seed s starts every point
from the same positions (paired comparisons across points).
"""

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import os
import re

import numpy as np

from bearing_formation.diagrams.yaml_files import read_yaml

EXAMPLE = """\
# A sweep for `formation sweep FILE --out DIR`; every key but scenario
# and seeds is optional.
name: g-and-speed        # the title of sweep.md (default: the file name)
scenario: uav-ugv        # built-in name (`formation list`) or scenario file
duration: 5.0            # simulated seconds per run (default: scenario's)
seeds: [1, 2, 3]         # or {count: 10, start: 1}: seeds 1..10
grid:                    # every combination of these values
  agents[1].controller.weights.K: [500.0, 1000.0]
random:                  # samples drawn from their own seed
  count: 2
  seed: 0                # default 0
  parameters:            # {uniform: [a, b]}, {log_uniform: [a, b]},
                         # or {choice: [values]}
    reference.speed: {uniform: [0.04, 0.08]}
perturb:                 # per run, from its seed: position + U(-h, h)
  ugv_1: {uniform_box: [0.05, 0.05, 0.0]}   # half-widths x, y, z [m]
# 2 grid values x 2 samples = 4 points, x 3 seeds = 12 runs. Key paths are
# those of the scenario's fields (`formation export uav-ugv`); agents by
# index (agents[1]) or by name (agents[ugv_1]).
"""

TOP_KEYS = ("name", "scenario", "duration", "seeds", "grid", "random",
            "perturb")
RANDOM_KEYS = ("count", "seed", "parameters")
DISTRIBUTIONS = ("uniform", "log_uniform", "choice")
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\[\]]+\])*)$")
_INDEX = re.compile(r"\[([^\[\]]+)\]")
# A run's perturbation stream: numpy's generator seeded by (this, seed).
_PERTURB_STREAM = 0x5EED


class SweepFileError(ValueError):
    """A sweep file that cannot run; the message names the key path."""


def _fail(path, message):
    raise SweepFileError(f"{path}: {message}")


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A checked sweep file.

    `base` is the scenario's dict form (`scenario_to_dict`) with the
    sweep's duration; `points` the parameter points, each a dict of key
    path -> value in the order of the file."""

    name: str
    scenario: str
    duration: float
    seeds: tuple
    points: tuple
    perturb: dict  # agent name -> (hx, hy, hz)
    base: dict
    source: dict  # the file's contents, for DIR/sweep.yaml

    @property
    def parameters(self):
        """The varied key paths, grid first."""
        return list(self.points[0]) if self.points else []


@dataclasses.dataclass(frozen=True)
class RunTask:
    """One run: a parameter point, a seed and what it resolves to.

    `scenario` is the resolved scenario's dict (what a worker builds), or
    None when the point's values are rejected (`error` says why)."""

    run_id: str
    point: int
    params: dict
    seed: int
    perturbation: dict  # agent name -> offset [dx, dy, dz]
    scenario: dict = None
    error: str = None


def parse_path(path):
    """'agents[1].controller.weights.G' -> ['agents', 1, 'controller',
    'weights', 'G'] (a bracket holding a name stays a string)."""
    if not isinstance(path, str) or not path:
        raise ValueError(f"a key path must be a non-empty string, got "
                         f"{path!r}")
    tokens = []
    for segment in path.split("."):
        match = _SEGMENT.match(segment)
        if not match:
            raise ValueError(f"bad key path {path!r} (expected keys "
                             "joined by '.', list items as [k])")
        tokens.append(match.group(1))
        for index in _INDEX.findall(match.group(2)):
            index = index.strip()
            tokens.append(int(index) if re.fullmatch(r"-?\d+", index)
                          else index)
    return tokens


def _step(node, token, done):
    """node[token], where a string names an agent in a list of agents."""
    where = done or "the scenario"
    if isinstance(node, list):
        if isinstance(token, str):
            names = [item.get("name") if isinstance(item, dict) else None
                     for item in node]
            if token not in names:
                raise ValueError(f"no item named {token!r} in {where} "
                                 f"(names: {', '.join(map(str, names))})")
            return names.index(token)
        if not -len(node) <= token < len(node):
            raise ValueError(f"index {token} out of range: {where} has "
                             f"{len(node)} items")
        return token
    if isinstance(node, dict):
        if not isinstance(token, str):
            raise ValueError(f"{where} is a mapping, not a list")
        return token
    raise ValueError(f"{where} holds {node!r}, which has no key "
                     f"{token!r}")


def set_path(data, path, value):
    """Sets the key path `path` in the nested dict `data` (in place). Every
    key but the last must exist; a missing last key is added (the scenario
    check then tells unknown keys from free mappings such as weights)."""
    tokens = parse_path(path)
    node, done = data, ""
    for token in tokens[:-1]:
        key = _step(node, token, done)
        if isinstance(node, dict) and key not in node:
            raise ValueError(f"{done or 'the scenario'} has no key "
                             f"{key!r}")
        done += f"[{key}]" if isinstance(node, list) else \
            (f".{key}" if done else key)
        node = node[key]
        if node is None:
            raise ValueError(f"{done} is null here; set it as a whole")
    key = _step(node, tokens[-1], done)
    node[key] = value


def _canonical(data):
    return json.dumps(data, sort_keys=True, separators=(",", ":"))


def run_id(scenario_dict, seed):
    """The id of a run: a hash of the resolved scenario and the seed."""
    text = _canonical({"scenario": scenario_dict, "seed": seed})
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _number(path, value, positive=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        _fail(path, f"must be a finite number, got {value!r}")
    if positive and value <= 0:
        _fail(path, f"must be positive, got {value!r}")
    return float(value)


def _integer(path, value, minimum=0):
    if isinstance(value, bool) or not isinstance(value, int) or \
            value < minimum:
        kind = "positive" if minimum == 1 else "non-negative"
        _fail(path, f"must be a {kind} integer, got {value!r}")
    return value


def _mapping(path, value, keys=None, required=()):
    """A mapping with only `keys` (any when None), `required` among them."""
    if not isinstance(value, dict):
        _fail(path, f"must be a mapping, got {value!r}")
    for key in value:
        if keys is not None and key not in keys:
            _fail(f"{path}.{key}" if path else key,
                  f"unknown key (expected one of {', '.join(keys)})")
    for key in required:
        if key not in value:
            _fail(f"{path}.{key}" if path else key, "missing")
    return value


def _seeds(value):
    if isinstance(value, list):
        if not value:
            _fail("seeds", "must not be empty")
        for k, seed in enumerate(value):
            _integer(f"seeds[{k}]", seed)
        if len(set(value)) != len(value):
            _fail("seeds", f"repeats a seed: {value!r}")
        return tuple(value)
    if isinstance(value, dict):
        _mapping("seeds", value, ("count", "start"), ("count",))
        count = _integer("seeds.count", value["count"], 1)
        start = _integer("seeds.start", value.get("start", 0))
        return tuple(range(start, start + count))
    _fail("seeds", f"must be a list of integers or {{count, start}}, got "
          f"{value!r}")


def _check_path(where, path, value, base):
    """A key path that names no field of the scenario is a bad sweep file
    (a bad value is a rejected point, found later)."""
    from bearing_formation.diagrams.scenario_io import scenario_from_dict
    data = copy.deepcopy(base)
    try:
        set_path(data, path, value)
    except ValueError as error:
        _fail(where, str(error))
    try:
        scenario_from_dict(data)
    except ValueError as error:
        if "unknown key" in str(error) or "unknown weight" in str(error):
            _fail(where, str(error).lstrip("."))


def _grid(value, base):
    _mapping("grid", value)
    axes = []
    for path, values in value.items():
        where = f"grid.{path}"
        if not isinstance(values, list) or not values:
            _fail(where, f"must be a non-empty list of values, got "
                  f"{values!r}")
        _check_path(where, path, values[0], base)
        axes.append((path, values))
    return axes


def _draw(rng, spec):
    kind, args = next(iter(spec.items()))
    if kind == "choice":
        return args[int(rng.integers(len(args)))]
    low, high = args
    if kind == "uniform":
        return float(rng.uniform(low, high))
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _distribution(where, spec):
    if not isinstance(spec, dict) or len(spec) != 1 or \
            next(iter(spec)) not in DISTRIBUTIONS:
        _fail(where, "must be one of {uniform: [a, b]}, {log_uniform: "
              f"[a, b]}}, {{choice: [values]}}; got {spec!r}")
    kind, args = next(iter(spec.items()))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            _fail(f"{where}.choice", f"must be a non-empty list, got "
                  f"{args!r}")
        return
    if not isinstance(args, list) or len(args) != 2:
        _fail(f"{where}.{kind}", f"must be [low, high], got {args!r}")
    low = _number(f"{where}.{kind}[0]", args[0], positive=kind != "uniform")
    high = _number(f"{where}.{kind}[1]", args[1], positive=kind != "uniform")
    if not low < high:
        _fail(f"{where}.{kind}", f"needs low < high, got {args!r}")


def _random(value, base):
    _mapping("random", value, RANDOM_KEYS, ("count", "parameters"))
    count = _integer("random.count", value["count"], 1)
    seed = _integer("random.seed", value.get("seed", 0))
    parameters = _mapping("random.parameters", value["parameters"])
    if not parameters:
        _fail("random.parameters", "must name at least one key path")
    rng = np.random.default_rng(seed)
    for path, spec in parameters.items():
        where = f"random.parameters.{path}"
        _distribution(where, spec)
        _check_path(where, path, _draw(np.random.default_rng(0), spec),
                    base)
    return [{path: _draw(rng, spec) for path, spec in parameters.items()}
            for _ in range(count)]


def _perturb(value, base):
    _mapping("perturb", value)
    agents = {agent["name"]: agent for agent in base.get("agents", [])}
    boxes = {}
    for name, spec in value.items():
        where = f"perturb.{name}"
        if name not in agents:
            _fail(where, f"unknown agent {name!r}; agents: "
                  f"{', '.join(agents)}")
        _mapping(where, spec, ("uniform_box",), ("uniform_box",))
        box = spec["uniform_box"]
        if not isinstance(box, list) or len(box) != 3:
            _fail(f"{where}.uniform_box", f"must be 3 half-widths [hx, hy, "
                  f"hz] in metres, got {box!r}")
        half = [_number(f"{where}.uniform_box[{k}]", h) for k, h in
                enumerate(box)]
        if min(half) < 0:
            _fail(f"{where}.uniform_box", f"half-widths must be "
                  f"non-negative, got {box!r}")
        if agents[name].get("kind") == "unicycle" and half[2] != 0:
            _fail(f"{where}.uniform_box[2]", "a unicycle lives at z = 0; "
                  f"the z half-width must be 0, got {box[2]!r}")
        boxes[name] = tuple(half)
    return boxes


def _base_scenario(name, folder):
    from bearing_formation.diagrams.library import get_scenario
    from bearing_formation.diagrams.scenario_io import (
        load_scenario,
        scenario_to_dict,
    )
    if not isinstance(name, str) or not name:
        _fail("scenario", f"must be a scenario name or file, got {name!r}")
    try:
        if name.endswith((".yaml", ".yml")) or os.path.sep in name:
            path = name if os.path.isabs(name) else os.path.join(folder, name)
            return scenario_to_dict(load_scenario(path))
        return scenario_to_dict(get_scenario(name))
    except ValueError as error:
        _fail("scenario", str(error))


def parse_sweep(data, name="sweep", folder="."):
    """Checks a sweep file's contents; returns a `Sweep`. Scenario files
    are found relative to `folder`."""
    if not isinstance(data, dict):
        raise SweepFileError("a sweep file holds a mapping with keys "
                             f"{', '.join(TOP_KEYS)}")
    _mapping("", data, TOP_KEYS, ("scenario", "seeds"))
    base = _base_scenario(data["scenario"], folder)
    if base.get("type") == "formation":
        _fail("scenario", "sweeps run the robot scenarios, not the "
              "kinematic formations of Ch. 4")
    if "duration" in data:
        base["duration"] = _number("duration", data["duration"],
                                   positive=True)
    seeds = _seeds(data["seeds"])
    axes = _grid(data.get("grid") or {}, base)
    samples = _random(data["random"], base) if data.get("random") else [{}]
    paths = [path for path, _ in axes]
    for path in samples[0]:
        if path in paths:
            _fail(f"random.parameters.{path}", "is also in the grid")
    combos = itertools.product(*(values for _, values in axes))
    points = tuple({**dict(zip(paths, combo)), **sample}
                   for combo in combos for sample in samples)
    title = data.get("name", name)
    if not isinstance(title, str):
        _fail("name", f"must be a string, got {title!r}")
    return Sweep(name=title, scenario=data["scenario"],
                 duration=float(base["duration"]), seeds=seeds,
                 points=points, perturb=_perturb(data.get("perturb") or {},
                                                 base),
                 base=base, source=data)


def load_sweep(path):
    """Reads and checks a sweep file; SweepFileError on any problem."""
    data = read_yaml(path, SweepFileError)
    stem = os.path.splitext(os.path.basename(path))[0]
    return parse_sweep(data, stem, os.path.dirname(os.path.abspath(path)))


def perturbation(boxes, seed):
    """Offsets of the initial positions of one run, from its seed alone."""
    rng = np.random.default_rng([_PERTURB_STREAM, seed])
    return {name: [float(v) for v in rng.uniform(-np.array(half),
                                                 np.array(half))]
            for name, half in boxes.items()}


def _resolve(sweep, params, offsets):
    """The scenario dict of a point and a perturbation; ValueError (with
    the scenario's key path) when a value is rejected."""
    from bearing_formation.diagrams.scenario_io import (
        scenario_from_dict,
        scenario_to_dict,
    )
    data = copy.deepcopy(sweep.base)
    for path, value in params.items():
        set_path(data, path, copy.deepcopy(value))
    for agent in data["agents"]:
        if agent["name"] in offsets:
            agent["position"] = [p + d for p, d in
                                 zip(agent["position"],
                                     offsets[agent["name"]])]
    try:
        return scenario_to_dict(scenario_from_dict(data)), None
    except ValueError as error:
        return data, str(error).lstrip(".")


def plan_runs(sweep):
    """Every run of the sweep, points in file order, seeds within."""
    tasks = []
    for k, params in enumerate(sweep.points):
        for seed in sweep.seeds:
            offsets = perturbation(sweep.perturb, seed)
            scenario, error = _resolve(sweep, params, offsets)
            tasks.append(RunTask(
                run_id=run_id(scenario, seed), point=k, params=params,
                seed=seed, perturbation=offsets,
                scenario=None if error else scenario, error=error))
    return tasks
