"""State lives in the Context: one built diagram serves many contexts."""

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario


def _simulator(built, seed):
    context = built.diagram.CreateDefaultContext()
    simulator = Simulator(built.diagram, context)
    ApplySimulatorConfig(built.scenario.simulator.config(), simulator)
    context = simulator.get_mutable_context()
    built.diagram.SetRandomContext(context, RandomGenerator(seed))
    built.set_initial_conditions(context)
    simulator.Initialize()
    return simulator


def _poses(built, context):
    return np.concatenate([
        handles.system.GetOutputPort("pose").Eval(
            handles.system.GetMyContextFromRoot(context))
        for handles in built.agents.values()])


def _statistics(built, context):
    return {name: mpc.GetOutputPort("solver_statistics").Eval(
        mpc.GetMyContextFromRoot(context)).copy()
        for name, mpc in built.mpcs.items()}


def test_two_contexts_interleaved_match_two_fresh_builds():
    scenario = get_scenario("team-noise")
    shared = build(scenario)
    a, b = _simulator(shared, 1), _simulator(shared, 2)
    for t in (0.15, 0.3):
        a.AdvanceTo(t)
        b.AdvanceTo(t)
    for seed, simulator in ((1, a), (2, b)):
        fresh = build(scenario)
        alone = _simulator(fresh, seed)
        alone.AdvanceTo(0.3)
        np.testing.assert_array_equal(
            _poses(shared, simulator.get_context()),
            _poses(fresh, alone.get_context()))
        for name, stats in _statistics(fresh, alone.get_context()).items():
            np.testing.assert_array_equal(
                _statistics(shared, simulator.get_context())[name], stats)
    # The two seeds did differ: the test compares two different runs.
    assert not np.array_equal(_poses(shared, a.get_context()),
                              _poses(shared, b.get_context()))


def test_a_used_context_set_back_and_initialized_reproduces_the_run():
    built = build(get_scenario("team"))
    simulator = _simulator(built, 0)
    context = simulator.get_mutable_context()
    initial = context.Clone()
    simulator.AdvanceTo(0.25)
    first = _poses(built, context)
    stats = _statistics(built, context)
    assert all(s[0] == 250 for s in stats.values())
    context.SetTimeStateAndParametersFrom(initial)
    simulator.Initialize()
    simulator.AdvanceTo(0.25)
    np.testing.assert_array_equal(_poses(built, context), first)
    for name, value in _statistics(built, context).items():
        np.testing.assert_array_equal(value, stats[name])


def test_a_context_cloned_mid_run_and_set_back_repeats_the_run():
    """Drake's copies of a follower's `WarmStart` are the object itself
    (a step stores a new one): a clone taken mid-run keeps its warm start
    while the original runs on, and set back to it the run repeats."""
    from pydrake.systems.analysis import InitializeParams
    built = build(get_scenario("team"))
    original = _simulator(built, 0)
    original.AdvanceTo(0.1)
    snapshot = original.get_context().Clone()
    mpc = built.mpcs["ugv_1"]

    def warm(context):
        return mpc.GetMyContextFromRoot(context).get_abstract_state(
            0).get_value()
    kept = warm(snapshot)
    entries = dict(vars(kept), solver=dict(kept.solver))
    original.AdvanceTo(0.2)
    assert warm(original.get_context()) is not kept
    assert warm(snapshot) is kept
    for key, value in entries.items():
        assert getattr(kept, key) is value or key == "solver", key
    assert kept.solver.keys() == entries["solver"].keys()
    assert all(kept.solver[k] is v for k, v in entries["solver"].items())
    poses, stats = _poses(built, original.get_context()), \
        _statistics(built, original.get_context())
    # Set back to the clone (not initialised: the warm starts kept).
    original.get_mutable_context().SetTimeStateAndParametersFrom(snapshot)
    original.Initialize(
        InitializeParams(suppress_initialization_events=True))
    original.AdvanceTo(0.2)
    np.testing.assert_array_equal(_poses(built, original.get_context()),
                                  poses)
    for name, value in _statistics(built, original.get_context()).items():
        np.testing.assert_array_equal(value, stats[name])
    assert stats["ugv_1"][0] == 200


def test_drake_random_simulation_per_seed_gives_the_formation_run():
    """One diagram, Drake's own Monte Carlo entry point, the CLI's seeds."""
    from pydrake.systems.analysis import RandomSimulation

    import bearing_formation

    scenario = bearing_formation.load_scenario("team-noise")
    diagram = bearing_formation.build_diagram(scenario)

    def make_simulator(generator):
        simulator = Simulator(diagram)
        ApplySimulatorConfig(scenario.simulator.config(), simulator)
        return simulator

    poses = {}
    for seed in (1, 2):
        def output(system, context, seed=seed):
            poses[seed] = np.concatenate([
                system.GetOutputPort(f"{agent.name}.pose").Eval(context)
                for agent in scenario.agents])
            return float(poses[seed][0])
        RandomSimulation(make_simulator, output, 0.2, RandomGenerator(seed))
        run = build(scenario).simulate(0.2, seed=seed)
        expected = np.concatenate([run.agents[agent.name].pose[:, -1]
                                   for agent in scenario.agents])
        np.testing.assert_array_equal(poses[seed], expected)
    assert not np.array_equal(poses[1], poses[2])


def test_step_recorder_keeps_only_step_times_unless_asked():
    # 4 bytes a step by default (long runs); the bench asks for the split.
    from bearing_formation.systems.mpc.follower import StepRecorder
    plain = StepRecorder()
    assert plain.step_times.itemsize == 4 and not plain.detail
    assert plain.linearize_times is None and plain.problems is None
    detailed = StepRecorder(keep_problems=True)
    assert detailed.detail and detailed.problems == []
    assert detailed.iterations is not None
    assert StepRecorder(detail=True).problems is None
