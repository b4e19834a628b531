"""The followers' `_update` bookkeeping around the MPC step: what it writes
into the state it is given, the slack it records, the fault inputs read
every step, and the problem reading it relies on (contiguous arrays, the
distance check, the clearance rows' constant kernel arguments)."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.scenario import ObstacleSpec
from bearing_formation.systems.mpc import follower_inputs
from bearing_formation.systems.mpc.clearance import ClearanceRows, KnownBody
from bearing_formation.systems.mpc.follower import FAULT_HANDLING
from bearing_formation.systems.mpc.quadrotor_follower import (
    QuadrotorFollowerMpc,
)
from bearing_formation.systems.mpc.unicycle_follower import (
    UnicycleFollowerMpc,
)

PILLAR = ObstacleSpec(name="pillar", shape="cylinder", center=[2.0, 0.0, 1.5],
                      radius=0.1, height=3.0)


@pytest.fixture(scope="module")
def team():
    """The team 0.02 s in (its start overlaps: the clearance rows are
    near), with its simulator."""
    built = build(get_scenario("team"))
    simulator = Simulator(built.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.02)
    return built, simulator


def _scratch(mpc, context):
    """A copy of `context`'s state to update into (as Drake's scratch
    state: it starts as the context's), and the context holding it."""
    own = mpc.CreateDefaultContext()
    own.SetStateAndParametersFrom(context)
    return own, own.get_mutable_state()


def test_update_writes_what_its_step_returned_into_the_given_state(team):
    built, simulator = team
    root = simulator.get_context()
    for mpc in built.mpcs.values():
        context = mpc.GetMyContextFromRoot(root)
        before = {i: context.get_discrete_state(i).get_value().copy()
                  for i in range(context.num_discrete_state_groups())}
        own, state = _scratch(mpc, context)
        calls = []
        step = mpc.step

        def spy(*args, **kwargs):  # the plan: a view of the state's
            plan = args[3].copy()
            calls.append((plan, step(*args, **kwargs)))
            return calls[-1][1]
        mpc.step = spy
        try:
            mpc._update(context, state)
        finally:
            del mpc.step
        (start, (command, plan, solved, iterations)), = calls
        # The step started from the context's plan.
        np.testing.assert_array_equal(start, before[int(mpc._plan_index)])
        assert solved
        discrete = own.get_discrete_state()
        np.testing.assert_array_equal(
            discrete.get_value(mpc._plan_index), plan)
        offset = discrete.get_value(mpc._disturbance_index) if isinstance(
            mpc, QuadrotorFollowerMpc) else 0.0
        np.testing.assert_array_equal(
            discrete.get_value(mpc._command_index), command + offset)
        statistics = discrete.get_value(mpc._statistics_index)
        old = before[int(mpc._statistics_index)]
        assert statistics.tolist() == [old[0] + 1, old[1], 0.0, iterations]
        # Nothing written into the context itself.
        for i, value in before.items():
            np.testing.assert_array_equal(
                context.get_discrete_state(i).get_value(), value)


def test_the_recorded_slack_is_the_models_slack_of_the_new_plan(team):
    built, simulator = team
    root = simulator.get_context()
    slacks = []
    for mpc in built.mpcs.values():
        context = mpc.GetMyContextFromRoot(root)
        own, state = _scratch(mpc, context)
        mpc._update(context, state)
        _, _, reference = mpc.read_problem(context)
        plan = own.get_discrete_state(mpc._plan_index).get_value()
        expected = mpc.model.slack(*mpc.qp.split(plan[1:]), reference)
        recorded = own.get_discrete_state(mpc._slack_index).get_value()
        assert recorded[0] == expected
        assert recorded[1] >= expected
        slacks.append(expected)
    assert max(slacks) > 0.0  # the overlapping start: some row binds


def test_unchecked_slack_is_slack_on_the_rows_arrays():
    rows = ClearanceRows([PILLAR], radius=0.14,
                         leader=KnownBody("leader", 0.3), look_ahead=0.1)
    mpc = UnicycleFollowerMpc(horizon=8, clearance=rows)
    rng = np.random.default_rng(3)
    X = rng.normal(size=(9, 4))
    U = rng.normal(size=(8, 2))
    normals = rng.normal(size=(1, rows.count, 3))
    for bounds in (rng.normal(size=(8, rows.count)),
                   rng.normal(size=(1, rows.count))):
        reference = {"clearance_normals": normals,
                     "clearance_bounds": bounds}
        value = mpc.model.unchecked_slack(X, U, normals[0], bounds)
        assert value == mpc.model.slack(X, U, reference)
        assert value > 0.0


def test_a_fault_input_fixed_mid_run_counts_from_the_next_step():
    built = build(get_scenario("team"))
    simulator = Simulator(built.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.01)
    mpc = built.mpcs["ugv_1"]
    context = mpc.GetMyContextFromRoot(simulator.get_mutable_context())
    predicted = FAULT_HANDLING.index("predicted_steps")
    assert context.get_discrete_state(mpc._fault_index).get_value()[
        predicted] == 0
    mpc.GetInputPort("bearing_valid").FixValue(context, [0.0])
    # The steps at 10 .. 15 ms (AdvanceTo leaves the events at its end
    # time to the next call).
    simulator.AdvanceTo(0.0155)
    assert context.get_discrete_state(mpc._fault_index).get_value()[
        predicted] == 6


@pytest.mark.parametrize("kind", ["quadrotor", "unicycle"])
def test_problem_of_strided_views_is_that_of_their_copies(kind):
    rng = np.random.default_rng(1)
    if kind == "quadrotor":
        mpc = QuadrotorFollowerMpc(horizon=6)
        own, message = rng.normal(size=(12, 2)), rng.normal(size=(13, 2))
    else:
        mpc = UnicycleFollowerMpc(horizon=6)
        own, message = rng.normal(size=(4, 2)), rng.normal(size=(5, 2))
    bearing = np.array([[0.6, 0.0], [0.6, 0.0], [0.52, 0.0]])
    strided = mpc.problem(own[:, 0], bearing[:, 0], message[:, 0], 2.0)
    copied = mpc.problem(own[:, 0].copy(), bearing[:, 0].copy(),
                         message[:, 0].copy(), 2.0)
    np.testing.assert_array_equal(strided[0], copied[0])
    for a, b in zip(strided[1:], copied[1:]):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("cls", [QuadrotorFollowerMpc, UnicycleFollowerMpc])
@pytest.mark.parametrize("distance", [0.0, -1.0, np.nan, np.inf])
def test_problem_rejects_a_distance_that_is_not_positive_and_finite(
        cls, distance):
    mpc = cls(horizon=4)
    size = 12 if cls is QuadrotorFollowerMpc else 4
    message = np.zeros(13 if cls is QuadrotorFollowerMpc else 5)
    with pytest.raises(RuntimeError, match="distance input must be positive"):
        mpc.problem(np.zeros(size), [0.6, 0.6, 0.52], message, distance)


def test_fixed_clearance_arguments_only_without_per_step_rows():
    assert follower_inputs.fixed_clearance_arguments(None) is \
        follower_inputs.clearance_arguments(None)
    leader_only = ClearanceRows(leader=KnownBody("leader", 0.3))
    fixed = follower_inputs.fixed_clearance_arguments(leader_only)
    expected = follower_inputs.clearance_arguments(leader_only)
    assert len(fixed) == len(expected)
    for a, b in zip(fixed, expected):
        np.testing.assert_array_equal(a, b)
    assert follower_inputs.fixed_clearance_arguments(
        ClearanceRows([PILLAR])) is None
    assert follower_inputs.fixed_clearance_arguments(ClearanceRows(
        neighbours=[KnownBody("other", 0.2)])) is None
