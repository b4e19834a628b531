"""bearing-formation: Drake systems and diagrams for bearing-only
leader-follower formations of quadrotors and unicycles with model predictive
control.

Everything installs under this one root: `bearing_formation.systems` (the
Drake systems and their maths) and `bearing_formation.diagrams` (scenarios,
builders, metrics and the `formation` command). The public API:

- `load_scenario(name_or_path)`: a built-in scenario or a YAML file;
- `add_scenario(builder, scenario, prefix="")`: its agents, sensors and
  controllers added to your `DiagramBuilder`; returns `ScenarioPorts`;
- `build_diagram(scenario)`: a Diagram with ports "{agent}.pose" and
  "{agent}.state", run with Drake's `Simulator` alone;
- `limit_blas_threads()`: opt in to one BLAS thread for the whole process
  (the `formation` command does; our MPCs' small matrices gain from it).

Importing this package imports neither Drake nor our systems: the names
above load on first use.
"""

__version__ = "0.1.0"

_API = {
    "load_scenario": "bearing_formation.diagrams.library",
    "add_scenario": "bearing_formation.diagrams.build",
    "build_diagram": "bearing_formation.diagrams.build",
    "AgentPorts": "bearing_formation.diagrams.ports",
    "ScenarioPorts": "bearing_formation.diagrams.ports",
    "limit_blas_threads": "bearing_formation.systems.mpc.follower",
}
__all__ = list(_API)


def __getattr__(name):
    if name not in _API:
        raise AttributeError(f"module 'bearing_formation' has no attribute "
                             f"{name!r}")
    import importlib
    return getattr(importlib.import_module(_API[name]), name)


def __dir__():
    return sorted(list(globals()) + __all__)
