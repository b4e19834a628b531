"""Drake's solvers behind ``--mpc-solver`` agree with the default (Riccati)
backend: the QP backends on the same QP, the NLP backends with the SQP
iterated to convergence, and all of them over the first closed-loop steps
of a follower."""

import numpy as np
import pytest
from pydrake.autodiffutils import (
    ExtractGradient,
    ExtractValue,
    InitializeAutoDiff,
)
from pydrake.solvers import IpoptSolver, SnoptSolver

from bearing_formation.systems.mpc.follower import WarmStart
from bearing_formation.systems.mpc.quadrotor_follower import (
    QuadrotorFollowerMpc,
)
from bearing_formation.systems.mpc.result import SolveResult, SolverFailure
from bearing_formation.systems.mpc.single_shooting import (
    SingleShootingBackend,
    _input_box,
    rollout_function,
    stage_hessian_blocks,
)
from bearing_formation.systems.mpc.solvers import (
    DrakeQpBackend,
    NlpBackend,
    converged_sqp,
    make_backend,
)
from bearing_formation.systems.mpc.unicycle_follower import (
    UnicycleFollowerMpc,
)

NLP = [pytest.param(name, marks=pytest.mark.skipif(
    not solver().available(), reason=f"{name} not available"))
    for name, solver in (("ipopt", IpoptSolver), ("snopt", SnoptSolver))]


def _quadrotor(horizon=20, rates=(0.1, 0.0, -0.3)):
    mpc = QuadrotorFollowerMpc(horizon=horizon)
    state = np.zeros(12)
    state[6:9] = rates
    g = np.array([0.8, 0.3, 0.2])
    message = np.concatenate([[0.1, 0.02, 0.0], np.zeros(6),
                              [0, 0, 0, 14.715]])
    return mpc, mpc.problem(state, g / np.linalg.norm(g), message, 0.4)


def _unicycle(horizon=20):
    mpc = UnicycleFollowerMpc(horizon=horizon)
    g = np.array([0.3, 0.1, 0.9])
    return mpc, mpc.problem(np.array([0, 0, 0, 0.2]), g / np.linalg.norm(g),
                            np.array([0.05, 0.01, 0.0, 0.0, 0.0]), 2.5,
                            holding=True)


def _nominal_loop(mpc, problem, steps):
    """Commands and plans of `steps` MPC steps on the prediction model as
    the plant (x0 of each step: the previous plan's x_1)."""
    x0, params, reference = problem
    plan, warm = np.zeros(mpc.qp.n + 1), WarmStart()
    commands, plans = [], []
    for _ in range(steps):
        command, plan, solved, _ = mpc.step(x0, params, reference, plan,
                                            warm)
        assert solved
        commands.append(command)
        plans.append(plan[1:])
        x0 = mpc.qp.split(plan[1:])[0][1].copy()
    return np.array(commands), np.array(plans)


def _converged_sqp(mpc, problem):
    """The NLP's minimiser from the first guess (`converged_sqp`)."""
    x0, params, reference = problem
    X, U = mpc._guess(np.zeros(mpc.qp.n + 1), x0, reference)
    X, U, _ = converged_sqp(mpc.qp, x0, X, U, params, reference)
    return X, U


@pytest.mark.parametrize("make", [_quadrotor, _unicycle])
def test_converged_sqp_is_a_fixed_point_of_the_real_time_iteration(make):
    mpc, problem = make()
    x0, params, reference = problem
    X, U = _converged_sqp(mpc, problem)
    # One more Gauss-Newton step from there stays there.
    qp = mpc.qp
    qp.linearize(x0, X, U, params, reference)
    z = make_backend(qp, "riccati").solve(qp.stack(X, U), None).z
    np.testing.assert_allclose(z, qp.stack(X, U), atol=1e-7)
    # A minimiser: moving towards the (feasible) first guess costs more
    # (the states of both the exact rollout of their inputs).
    rollout = rollout_function(qp.model)
    cost = qp.cost(rollout(x0, U, params, qp.h, False)[0], U, reference)
    _, U_first = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    C = np.asarray(qp.model.input_matrix)
    assert np.all(U_first @ C.T >= qp.model.input_lower - 1e-12)
    assert np.all(U_first @ C.T <= qp.model.input_upper + 1e-12)
    for t in (1e-4, 1e-3, 1e-2):
        U_near = U + t * (U_first - U)
        X_near = rollout(x0, U_near, params, qp.h, False)[0]
        assert qp.cost(X_near, U_near, reference) > cost


def test_converged_sqp_reports_what_it_could_not_do():
    mpc, problem = _quadrotor()
    x0, params, reference = problem
    X, U = mpc._guess(np.zeros(mpc.qp.n + 1), x0, reference)
    with pytest.raises(SolverFailure, match="after 1 iterations"):
        converged_sqp(mpc.qp, x0, X, U, params, reference, max_iterations=1)
    for bad, match in (({"max_iterations": 0}, "max_iterations"),
                       ({"max_iterations": 2.5}, "max_iterations"),
                       ({"tolerance": 0.0}, "tolerance"),
                       ({"tolerance": float("nan")}, "tolerance")):
        with pytest.raises(ValueError, match=match):
            converged_sqp(mpc.qp, x0, X, U, params, reference, **bad)
    with pytest.raises(ValueError, match=r"U \(20, 4\).*\(19, 4\)"):
        converged_sqp(mpc.qp, x0, X, U[1:], params, reference)
    with pytest.raises(ValueError, match=r"x0 must be \(12,\).*\(11,\)"):
        converged_sqp(mpc.qp, x0[1:], X, U, params, reference)
    U_bad = U.copy()
    U_bad[3, 1] = np.nan
    with pytest.raises(ValueError,
                       match=r"U must be finite, got nan at U\[3, 1\]$"):
        converged_sqp(mpc.qp, x0, X, U_bad, params, reference)
    with pytest.raises(ValueError, match="max_iterations"):
        converged_sqp(mpc.qp, x0, X, U, params, reference,
                      max_iterations=True)


def test_a_linearisation_of_its_own_leaves_a_followers_jacobians_alone():
    # A step keeps the warm start's Jacobians between refreshes; a
    # linearisation in between without that warm start (the converged
    # SQP, the bench's naive step) must not lend the step its own.
    mpc, (x0, params, reference) = _unicycle()
    mpc.jacobian_interval = 10  # (the scenarios' default)
    warm = WarmStart()
    _, plan, _, _ = mpc.step(x0, params, reference, np.zeros(mpc.qp.n + 1),
                             warm)
    X, U = mpc.qp.split(plan[1:])
    converged_sqp(mpc.qp, x0, X, U, params, reference)
    assert mpc.qp._jacobians is not warm.jacobians
    mpc.step(x0, params, reference, plan, warm)
    assert warm.steps_since_refresh == 2  # no refresh: the kept ones
    assert mpc.qp._jacobians is warm.jacobians


@pytest.mark.parametrize("solver", ["drake-osqp", "clarabel"])
@pytest.mark.parametrize("make", [_quadrotor, _unicycle])
def test_drake_qp_backends_follow_the_default_over_the_first_steps(
        solver, make):
    mpc, problem = make()
    fast_commands, fast_plans = _nominal_loop(mpc, problem, 4)
    mpc.backend = make_backend(mpc.qp, solver)
    commands, plans = _nominal_loop(mpc, problem, 4)
    # The same QPs: Clarabel converges to 1e-8 (interior point), Drake's
    # OSQP stops at eps 1e-6 on the scaled problem.
    atol = 1e-6 if solver == "clarabel" else 1e-4
    scale = 1.0 + np.abs(fast_commands)
    assert np.all(np.abs(commands - fast_commands) <= atol * scale)
    np.testing.assert_allclose(plans, fast_plans, atol=10 * atol)


@pytest.mark.parametrize("solver, horizon, stages_per_block", [
    ("clarabel", 10, 1), ("clarabel", 10, 3), ("clarabel", 10, 4),
    ("clarabel", 3, 4), ("drake-osqp", 10, 3)])
def test_condensed_program_is_the_qp_and_follows_its_changes(
        solver, horizon, stages_per_block):
    # N = 10: blocks of 3 stages leave a shorter last one; N = 3 is one
    # block shorter than asked.
    mpc, (x0, params, reference) = _quadrotor(horizon=horizon)
    qp = mpc.qp
    backend = DrakeQpBackend(qp, solver, stages_per_block=stages_per_block)
    # Clarabel converges to 1e-8; OSQP stops at eps 1e-4 and polishes.
    atol = 1e-6 if solver == "clarabel" else 1e-4
    exact = make_backend(qp, "riccati")
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    results = []
    for _ in range(2):
        qp.linearize(x0, X, U, params, reference)
        result = backend.solve(qp.stack(X, U), None)
        assert result.success
        assert result.iterations > 0  # the solver's, for the statistics
        # The rolled-out states satisfy the QP's gap and dynamics rows.
        dz = result.z - qp.z_bar
        A = qp.A_layout.csc()
        n_eq = (qp.N + 1) * qp.model.nx
        np.testing.assert_allclose((A @ dz)[:n_eq], qp.lower[:n_eq],
                                   atol=1e-9)
        reference_z = exact.solve(qp.stack(X, U), None, WarmStart()).z
        np.testing.assert_allclose(result.z, reference_z, atol=atol)
        results.append(result.z)
        qp.W = 2.0 * qp.W  # a new Hessian reaches the program
    assert not np.allclose(*results)
    # The eliminated states are gone from the program's unknowns.
    M = min(stages_per_block, qp.N)
    blocks = -(-qp.N // M)
    assert backend.y.size == (blocks + 1) * qp.model.nx + qp.N * qp.model.nu


@pytest.mark.parametrize("stages_per_block", [0, 2.0, True])
def test_bad_condensing_raises(stages_per_block):
    mpc, _ = _quadrotor(horizon=4)
    with pytest.raises(ValueError, match="stages_per_block"):
        DrakeQpBackend(mpc.qp, "clarabel", stages_per_block=stages_per_block)


def test_unknown_drake_qp_solver_raises():
    mpc, _ = _quadrotor(horizon=4)
    with pytest.raises(ValueError, match="'gurobi'"):
        DrakeQpBackend(mpc.qp, "gurobi")


@pytest.mark.parametrize("solver", NLP)
@pytest.mark.parametrize("make", [_quadrotor, _unicycle])
@pytest.mark.parametrize("backend", [NlpBackend, SingleShootingBackend])
def test_nlp_backends_reach_the_converged_sqp(solver, make, backend):
    mpc, problem = make()
    X, U = _converged_sqp(mpc, problem)
    x0, params, reference = problem
    qp = mpc.qp
    nlp = backend(qp, solver)
    X_guess, U_guess = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    result = nlp.solve(qp.stack(X_guess, U_guess), None, x0, params,
                       reference)
    assert result.success
    X_nlp, U_nlp = qp.split(result.z)
    # IPOPT stops at a KKT error of 1e-8 (1e-5 in the single-shooting
    # program's scaling), SNOPT at a relative optimality of 1e-6 (1e-8 and
    # its rows feasible to 1e-9 there), on inputs of order 1 to 15
    # (torques, thrust, speeds).
    single = backend is SingleShootingBackend
    atol = 1e-5 if solver == "ipopt" else (1e-4 if single else 1e-3)
    np.testing.assert_allclose(U_nlp, U, atol=atol)
    np.testing.assert_allclose(X_nlp, X, atol=atol)
    assert qp.cost(X_nlp, U_nlp, reference) == pytest.approx(
        qp.cost(X, U, reference), rel=1e-6)
    if single:  # the states: the exact rollout of the inputs from x0
        assert result.iterations > 0
        np.testing.assert_array_equal(X_nlp[0], x0)
        np.testing.assert_allclose(
            X_nlp[1:], qp.model.rk4(X_nlp[:-1], U_nlp, params, qp.h,
                                    False)[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", NLP)
def test_nlp_backends_follow_the_default_over_the_first_steps(solver):
    mpc, problem = _quadrotor()
    fast_commands, _ = _nominal_loop(mpc, problem, 4)
    mpc.backend = make_backend(mpc.qp, solver)
    mpc.solver_name = solver
    commands, _ = _nominal_loop(mpc, problem, 4)
    # The default does one Gauss-Newton step a step (real-time iteration),
    # the NLP solvers converge: from the cold first guess they differ by
    # that step's linearisation error (1.1e-4 measured), which the
    # iteration contracts (IPOPT: 6e-6 from the second step); SNOPT's own
    # tolerance (relative optimality 1e-6) leaves about 2e-4.
    scale = 1.0 + np.abs(fast_commands)
    error = np.max(np.abs(commands - fast_commands) / scale, axis=1)
    assert error[0] < 5e-4
    assert np.all(error[1:] < (2e-5 if solver == "ipopt" else 5e-4))


def test_nlp_evaluators_match_their_autodiff_gradients():
    mpc, (x0, params, reference) = _quadrotor(horizon=6)
    qp = mpc.qp
    nlp = NlpBackend(qp, "ipopt", stages_per_block=4)
    nlp.params, nlp.reference = params, reference
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    rng = np.random.default_rng(3)
    nlp.z_ref = qp.stack(X, U) + 0.01 * rng.normal(size=qp.n)
    nlp.scale = nlp._gauss_newton_scale(*qp.split(nlp.z_ref), reference)
    bindings = nlp.prog.generic_constraints() + nlp.prog.generic_costs()
    assert len(bindings) == 4  # two blocks (4 + 2 stages), each twice
    for binding in bindings:
        evaluator = binding.evaluator()
        w = 0.1 * rng.normal(size=evaluator.num_vars())
        value = np.atleast_1d(evaluator.Eval(w))
        derivatives = evaluator.Eval(InitializeAutoDiff(w))
        jacobian = ExtractGradient(np.atleast_1d(derivatives))
        numeric = np.stack([
            (np.atleast_1d(evaluator.Eval(w + e)) -
             np.atleast_1d(evaluator.Eval(w - e))) / 2e-6
            for e in 1e-6 * np.eye(w.size)], axis=1)
        np.testing.assert_allclose(jacobian, numeric,
                                   atol=1e-5 * (1 + np.abs(numeric).max()))
        assert value.shape == (evaluator.num_outputs(),)
        pattern = evaluator.gradient_sparsity_pattern()
        if pattern is not None:  # every nonzero is declared
            declared = np.zeros(jacobian.shape, dtype=bool)
            declared[tuple(np.array(pattern).T)] = True
            assert np.all(declared | (jacobian == 0))


@pytest.mark.parametrize("solver", NLP)
def test_a_non_finite_problem_is_a_failed_nlp_step(solver):
    mpc, (x0, params, reference) = _quadrotor(horizon=10)
    mpc.backend = make_backend(mpc.qp, solver)
    mpc.solver_name = solver
    bad = dict(reference, bearing=np.full((1, 3), np.nan))
    command, plan, solved, _ = mpc.step(x0, params, bad,
                                        np.zeros(mpc.qp.n + 1), WarmStart())
    assert not solved
    assert np.all(np.isfinite(command)) and np.all(np.isfinite(plan))


def test_a_drake_error_is_a_solver_failure():
    mpc, (x0, params, reference) = _quadrotor(horizon=10)
    nlp = NlpBackend(mpc.qp, "ipopt", options={"no_such_option": 1})
    X, U = mpc._guess(np.zeros(mpc.qp.n + 1), x0, reference)
    with pytest.raises(SolverFailure, match="Ipopt"):
        nlp.solve(mpc.qp.stack(X, U), None, x0, params, reference)


@pytest.mark.parametrize("kwargs, match", [
    ({"solver": "cplex"}, "cplex"),
    ({"stages_per_block": 0}, "stages_per_block"),
])
def test_bad_nlp_settings_raise(kwargs, match):
    mpc, _ = _quadrotor(horizon=4)
    with pytest.raises(ValueError, match=match):
        NlpBackend(mpc.qp, **kwargs)


def test_osqp_backend_solves_the_closed_loop_with_the_clearance_row():
    # The thesis' overlapping start: the leader's clearance row binds at
    # weight 1e6 from the first step (it failed every step at 400 ADMM
    # iterations).
    import dataclasses
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.library import get_scenario
    scenario = get_scenario("uav-uav")
    agents = [dataclasses.replace(a, controller=dataclasses.replace(
        a.controller, solver="osqp")) if a.role == "follower" else a
        for a in scenario.agents]
    built = build(scenario.replace(agents=agents))
    run = built.simulate(0.02)
    stats = run.mpc_stats["uav_follower"]
    assert stats["solves"] == 20
    assert stats["failures"] == 0
    assert stats["clearance"]["slack_steps"] > 0  # the row did bind


@pytest.mark.skipif(not IpoptSolver().available(), reason="no IPOPT")
def test_nlp_backend_steps_a_scenario_with_its_clearance_rows():
    # The scenario's follower has the leader's clearance row (and the
    # reference its flags): two closed-loop steps solve.
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.library import get_scenario
    built = build(get_scenario("uav-uav").with_mpc_settings(solver="ipopt"))
    assert built.mpcs["uav_follower"].clearance is not None
    run = built.simulate(0.002)
    assert run.mpc_stats["uav_follower"]["solves"] == 2
    assert run.mpc_stats["uav_follower"]["failures"] == 0


@pytest.mark.parametrize("per_stage", [False, True])
@pytest.mark.parametrize("make", [_quadrotor, _unicycle])
def test_compiled_rollout_is_the_models_rk4(make, per_stage):
    mpc, (x0, params, reference) = make(horizon=6)
    qp = mpc.qp
    rng = np.random.default_rng(5)
    if per_stage:  # the leader's velocity and distance given per stage
        params = {key: value + 0.01 * rng.normal(size=(qp.N,) +
                                                 value.shape[1:])
                  for key, value in params.items()}
    U = mpc._guess(np.zeros(qp.n + 1), x0, reference)[1] + \
        0.1 * rng.normal(size=(qp.N, qp.model.nu))
    # The follower models' rollout is their compiled RK4 chained, not a
    # model.rk4 call a stage.
    def refuse(*args):
        raise AssertionError("model.rk4 called")
    qp.model.rk4 = refuse
    rollout = rollout_function(qp.model)
    X, Ad, Bd = rollout(x0, U, params, qp.h, True)
    X_only = rollout(x0, U, params, qp.h, False)
    del qp.model.rk4
    x_next, Ad_ref, Bd_ref = qp.model.rk4(X[:-1], U, params, qp.h, True)
    # The stages chained in one call are the same arithmetic as each
    # stage's step from its start: the same bits.
    np.testing.assert_array_equal(X[0], x0)
    np.testing.assert_array_equal(X[1:], x_next)
    np.testing.assert_array_equal(Ad, Ad_ref)
    np.testing.assert_array_equal(Bd, Bd_ref)
    np.testing.assert_array_equal(X_only[0], X)
    assert X_only[1].shape[0] == X_only[2].shape[0] == 0
    # Any other model: one model.rk4 call a stage, the same numbers.
    class Other:
        def rk4(self, *args):
            return qp.model.rk4(*args)
    X2, Ad2, Bd2 = rollout_function(Other())(x0, U, params, qp.h, True)
    np.testing.assert_array_equal(X2, X)
    np.testing.assert_array_equal(Ad2, Ad)
    np.testing.assert_array_equal(Bd2, Bd)
    assert rollout_function(Other())(x0, U, params, qp.h, False)[1] is None


class _SmallBlocks(SingleShootingBackend):
    """The cost's model in blocks of 10 unknowns (a horizon of 6: 24
    unknowns in blocks of 10, 10 and 4)."""
    COST_BLOCK = 10


@pytest.mark.parametrize("solver", ["ipopt", "snopt"])
@pytest.mark.parametrize("scaling", SingleShootingBackend.SCALINGS)
def test_single_shooting_cost_and_gradient(scaling, solver):
    # The solvers call the visualization callback at a point before they
    # evaluate the cost there: the cost's model (its blocks summed) then
    # has the cost of the rolled-out plan as its value and the cost's
    # gradient (numeric here) chained through the scaling as its AutoDiff
    # gradient.
    mpc, (x0, params, reference) = _quadrotor(horizon=6)
    qp = mpc.qp
    nlp = _SmallBlocks(qp, solver, scaling=scaling)
    nlp.x0, nlp.params, nlp.reference = x0, params, reference
    rng = np.random.default_rng(4)
    nlp.U_ref = mpc._guess(np.zeros(qp.n + 1), x0, reference)[1] + \
        0.1 * rng.normal(size=(qp.N, qp.model.nu))
    nlp.D = nlp._scale(nlp.U_ref)
    bindings = nlp.prog.GetAllCosts()
    assert [b.variables().size for b in bindings] == [10, 10, 4]
    # SNOPT moves linear costs into its constant objective row.
    assert {type(b.evaluator()).__name__ for b in bindings} == {
        "L1NormCost" if solver == "snopt" else "LinearCost"}

    def model(v):
        """The model's value and gradient at v, its blocks summed."""
        value, gradient = 0.0, np.zeros(v.size)
        for binding in bindings:
            rows = [nlp.prog.FindDecisionVariableIndex(var)
                    for var in binding.variables()]
            y = binding.evaluator().Eval(InitializeAutoDiff(v[rows]))
            value += float(ExtractValue(y)[0, 0])
            gradient[rows] += ExtractGradient(y)[0]
        return value, gradient

    def cost(v):
        U = nlp.inputs_of(v)
        X, _, _ = rollout_function(qp.model)(x0, U, params, qp.h, False)
        return qp.cost(X, U, reference)
    v = 0.1 * rng.normal(size=nlp.v.size)
    [callback] = nlp.prog.visualization_callbacks()
    callback.evaluator().Eval(v)
    callback.evaluator().Eval(v)  # asked again: the model is there
    assert nlp.evaluations == 1
    np.testing.assert_array_equal(nlp._model_point, v)
    value, gradient = model(v)
    assert value == pytest.approx(cost(v), rel=1e-12)
    numeric = np.array([(cost(v + e) - cost(v - e)) / 2e-6
                        for e in 1e-6 * np.eye(v.size)])
    np.testing.assert_allclose(gradient, numeric,
                               atol=1e-5 * (1 + np.abs(numeric).max()))


@pytest.mark.parametrize("solver", NLP)
def test_single_shooting_models_each_problem_afresh(solver):
    # A model left anchored at v = 0 by the last problem is not taken for
    # the next one's there: its first evaluation is its start, U_ref.
    mpc, (x0, params, reference) = _quadrotor(horizon=6)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    nlp = SingleShootingBackend(qp, solver, start="plan")
    evaluated = []
    evaluate = nlp.evaluate

    def recording(U, gradient=True):
        evaluated.append(np.array(U))
        return evaluate(U, gradient)
    nlp.evaluate = recording
    nlp._model_point = np.zeros(nlp.v.size)
    assert nlp.solve(qp.stack(X, U), None, x0, params, reference).success
    np.testing.assert_array_equal(evaluated[0], U)


@pytest.mark.parametrize("solver", NLP)
def test_single_shooting_catches_a_cost_model_left_behind(solver):
    # A solver that evaluated the cost without the callback first would
    # optimise a stale model: the solve must fail, not return its point.
    mpc, (x0, params, reference) = _quadrotor(horizon=6)
    qp = mpc.qp

    class FirstModelOnly(_SmallBlocks):
        def model_cost_at(self, v):
            if self.evaluations == 0:
                super().model_cost_at(v)
            else:
                self.evaluations += 1
    nlp = FirstModelOnly(qp, solver)
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    with pytest.raises(SolverFailure, match="cost model was not evaluated "
                       "at the solution"):
        nlp.solve(qp.stack(X, U), None, x0, params, reference)


def _saturating_quadrotor():
    """A quadrotor follower spinning fast enough that its plan holds 37 of
    the 80 rotor rows at their limits."""
    return _quadrotor(rates=(2.0, 0.0, -3.0))


@pytest.mark.parametrize("solver", NLP)
def test_screened_rows_give_the_whole_programs_solution(solver):
    # Handed no rows at first (the cold guess is far from every limit),
    # the solution breaks some; solved again with them it must be the
    # converged SQP's, which holds rows at their limits.
    mpc, problem = _saturating_quadrotor()
    x0, params, reference = problem
    qp = mpc.qp
    X, U = _converged_sqp(mpc, problem)
    rows = SingleShootingBackend(qp, solver)._C
    held = np.isclose(U @ rows.T, 0.0, atol=1e-6) | \
        np.isclose(U @ rows.T, 1.0, atol=1e-6)
    assert held.sum() == 37
    X_guess, U_guess = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    z_guess = qp.stack(X_guess, U_guess)
    solutions = {}
    for rows_within in (None, 0.0):
        nlp = SingleShootingBackend(qp, solver, start="plan",
                                    rows_within=rows_within)
        result = nlp.solve(z_guess, None, x0, params, reference)
        assert result.success
        solutions[rows_within] = qp.split(result.z)[1]
        if rows_within is None:
            assert (nlp.rows_handed, nlp.row_solves) == (80, 1)
        else:
            assert nlp.row_solves >= 2 and 0 < nlp.rows_handed <= 80
    atol = 1e-5 if solver == "ipopt" else 1e-4
    np.testing.assert_allclose(solutions[0.0], U, atol=atol)
    np.testing.assert_allclose(solutions[0.0], solutions[None], atol=atol)
    applied = solutions[0.0] @ rows.T
    assert applied.min() > -1e-7 and applied.max() < 1 + 1e-7


@pytest.mark.skipif(not SnoptSolver().available(), reason="no SNOPT")
def test_snopt_solves_long_horizons_by_conjugate_gradients():
    # The thesis' horizon (80 stages, 320 unknowns) gets SNOPT's conjugate
    # gradients, a short one (80 unknowns) its dense reduced Hessian; the
    # long one still reaches the converged SQP, rotor rows held included.
    solver_id = SnoptSolver().solver_id().name()
    # 50 stages are 200 unknowns, the largest program kept dense.
    for horizon in (20, 50):
        options = SingleShootingBackend(
            _quadrotor(horizon=horizon)[0].qp, "snopt").options.options
        assert not set(SingleShootingBackend.SNOPT_CG_OPTIONS) & set(
            options[solver_id])
    mpc, problem = _quadrotor(horizon=80, rates=(2.0, 0.0, -3.0))
    x0, params, reference = problem
    qp = mpc.qp
    X, U = _converged_sqp(mpc, problem)
    rows = SingleShootingBackend(qp, "snopt")._C
    assert np.count_nonzero(np.isclose(U @ rows.T, 0.0, atol=1e-6) |
                            np.isclose(U @ rows.T, 1.0, atol=1e-6)) == 266
    X_guess, U_guess = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    z_guess = qp.stack(X_guess, U_guess)
    # Options given are kept over the defaults: SNOPT's own, dense.
    dense = {"Reduced Hessian dimension": 2000, "CG tolerance": 0.01}
    evaluations = {}
    for given in ({}, dense):
        nlp = SingleShootingBackend(qp, "snopt", start="plan",
                                    options=given)
        options = nlp.options.options[solver_id]
        assert options["Reduced Hessian dimension"] == (2000 if given
                                                        else 50)
        assert options["CG tolerance"] == (0.01 if given else 0.1)
        result = nlp.solve(z_guess, None, x0, params, reference)
        assert result.success
        np.testing.assert_allclose(qp.split(result.z)[1], U, atol=1e-4)
        evaluations[bool(given)] = result.iterations
    # SNOPT reads the options (it ignores a misspelt one without a word):
    # the two QP solvers take different paths.
    assert evaluations[True] != evaluations[False]


@pytest.mark.skipif(not IpoptSolver().available(),
                    reason="ipopt not available")
def test_ipopt_is_handed_only_the_rows_near_their_limits():
    # IPOPT's default: from a start far from every limit no row is handed
    # and none is broken (one solve); near the saturating plan the held
    # rows and their neighbours, not all 80.
    mpc, problem = _quadrotor()
    x0, params, reference = problem
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    nlp = SingleShootingBackend(qp, "ipopt", start="plan")
    assert nlp.rows_within == 0.2
    assert nlp.solve(qp.stack(X, U), None, x0, params, reference).success
    assert (nlp.rows_handed, nlp.row_solves) == (0, 1)
    mpc, problem = _saturating_quadrotor()
    x0, params, reference = problem
    X, U = _converged_sqp(mpc, problem)
    result = nlp.solve(qp.stack(X, U), None, x0, params, reference)
    assert result.success and nlp.row_solves == 1
    assert 37 <= nlp.rows_handed < 80
    np.testing.assert_allclose(qp.split(result.z)[1], U, atol=1e-5)


def test_stage_hessian_blocks_are_the_gauss_newton_hessians():
    mpc, (x0, params, reference) = _quadrotor(horizon=5)
    qp = mpc.qp
    N, nx, nu = qp.N, qp.model.nx, qp.model.nu
    U = mpc._guess(np.zeros(qp.n + 1), x0, reference)[1]
    X, Ad, Bd = rollout_function(qp.model)(x0, U, params, qp.h, True)
    _, Jx, Ju = qp.model.stage_residuals(X[:-1], U, reference)
    _, JN = qp.model.terminal_residuals(X[-1], reference)
    # J^T W J with J the residuals' Jacobian in the inputs (rolled out).
    G = np.zeros((N + 1, nx, N * nu))
    for k in range(N):
        G[k + 1] = Ad[k] @ G[k]
        G[k + 1][:, k * nu:(k + 1) * nu] += Bd[k]
    H = np.zeros((N * nu, N * nu))
    for k in range(N):
        J = Jx[k] @ G[k]
        J[:, k * nu:(k + 1) * nu] += Ju[k]
        H += J.T @ (qp.W[:, None] * J)
    J = JN @ G[N]
    H += J.T @ (qp.WN[:, None] * J)
    blocks = stage_hessian_blocks(Ad, Bd, Jx, Ju, qp.W, JN, qp.WN)
    for k in range(N):
        np.testing.assert_allclose(
            blocks[k], H[k * nu:(k + 1) * nu, k * nu:(k + 1) * nu],
            rtol=1e-10, atol=1e-10 * np.abs(H).max())


def test_single_rows_become_input_bounds():
    C = np.array([[2.0, 0.0], [0.0, -4.0], [1.0, 0.0]])
    lower, upper = _input_box(C, np.array([-2.0, -8.0, -0.5]),
                              np.array([4.0, np.inf, 3.0]))
    # 2 u_0 in [-2, 4] and u_0 in [-0.5, 3]; -4 u_1 in [-8, inf).
    np.testing.assert_array_equal(lower, [-0.5, -np.inf])
    np.testing.assert_array_equal(upper, [2.0, 2.0])
    mpc, _ = _quadrotor(horizon=3)
    nlp = SingleShootingBackend(mpc.qp, "ipopt")
    # The quadrotor's box on tau_x, tau_y and T: bounds; the rotor rows:
    # the linear constraint.
    assert nlp._C.shape == (4, 4)
    np.testing.assert_array_equal(nlp._box[0], [-1, -1, -np.inf, 6])


@pytest.mark.parametrize("kwargs, match", [
    ({"solver": "cplex"}, "cplex"),
    ({"scaling": "cholesky"}, "cholesky"),
    ({"start": "zero"}, "zero"),
    ({"rows_within": -0.1}, "rows_within .* got -0.1"),
    ({"rows_within": float("nan")}, "rows_within .* got nan"),
    ({"rows_within": "all"}, "rows_within .* got 'all'"),
    ({"rows_within": True}, "rows_within .* got True"),
])
def test_bad_single_shooting_settings_raise(kwargs, match):
    mpc, _ = _quadrotor(horizon=4)
    with pytest.raises(ValueError, match=match):
        SingleShootingBackend(mpc.qp, **kwargs)


@pytest.mark.parametrize("solver", NLP)
def test_single_shooting_starts_from_the_qp_solution(solver):
    # The start is the linearised QP's solution (one Gauss-Newton step
    # from the shifted plan, as the real-time iteration takes it); both
    # starts reach the same optimum, the QP's with fewer evaluations.
    mpc, (x0, params, reference) = _quadrotor()
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    X[0] = x0
    z_plan = qp.stack(X, U)
    exact = make_backend(qp, "riccati").solve(z_plan, None)
    assert exact.success
    from_qp = SingleShootingBackend(qp, solver)
    np.testing.assert_array_equal(from_qp.start_point(z_plan), exact.z)
    from_plan = SingleShootingBackend(qp, solver, start="plan")
    assert from_plan.start_point(z_plan) is z_plan
    # A plan the QP was not linearised about: that plan, not the QP's
    # solution about another.
    z_other = z_plan + 1e-3
    assert from_qp.start_point(z_other) is z_other
    # Over closed-loop steps on the model (after the first, cold one) the
    # QP's start needs fewer evaluations (measured: IPOPT 13-15 against
    # 17, SNOPT 22 against 26) and gives the same commands.
    commands, evaluations = {}, {}
    for start in SingleShootingBackend.STARTS:
        mpc, problem = _quadrotor()
        mpc.backend = SingleShootingBackend(mpc.qp, solver, start=start)
        mpc.solver_name = solver
        x0, params, reference = problem
        plan, warm = np.zeros(mpc.qp.n + 1), WarmStart()
        commands[start], evaluations[start] = [], []
        for _ in range(4):
            command, plan, solved, count = mpc.step(x0, params, reference,
                                                    plan, warm)
            assert solved
            commands[start].append(command)
            evaluations[start].append(count)
            x0 = mpc.qp.split(plan[1:])[0][1].copy()
    assert all(a < b for a, b in zip(evaluations["qp"][1:],
                                     evaluations["plan"][1:]))
    scale = 1.0 + np.abs(np.array(commands["plan"]))
    atol = 1e-5 if solver == "ipopt" else 5e-4
    assert np.all(np.abs(np.array(commands["qp"]) -
                         np.array(commands["plan"])) <= atol * scale)


def test_single_shooting_starts_from_the_plan_without_a_qp_solution():
    mpc, (x0, params, reference) = _quadrotor(horizon=6)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    z_plan = qp.stack(X, U)
    nlp = SingleShootingBackend(qp, "ipopt")

    class Unsolved:
        def solve(self, z_guess, y_guess):
            return SolveResult(z=np.full_like(z_guess, np.nan), y=None,
                               success=False, iterations=0, status="x")
    nlp._qp_backend = Unsolved()
    assert nlp.start_point(z_plan) is z_plan


def _nlp_starts_example():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "examples" / \
        "compare_nlp_starts.py"
    spec = importlib.util.spec_from_file_location("compare_nlp_starts", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


@pytest.mark.skipif(not IpoptSolver().available(),
                    reason="ipopt not available")
def test_nlp_starts_example_reaches_the_sqp_from_both_starts():
    report = _nlp_starts_example().compare("ipopt", steps=2, duration=0.02)
    assert set(report) == {"qp", "plan"}
    for row in report.values():
        assert row["steps"] == 2
        assert row["evaluations_median"] > 0
        # IPOPT's tolerance on inputs of order 1 to 15 (as above).
        assert row["max_error_from_sqp"] < 1e-5


def test_nlp_starts_example_rejects_no_steps():
    with pytest.raises(ValueError, match="steps must be at least 1, got 0"):
        _nlp_starts_example().compare("ipopt", steps=0)


def test_single_shooting_starts_from_the_plan_without_a_riccati_form(
        monkeypatch):
    from bearing_formation.systems.mpc import single_shooting

    def no_riccati_form(qp):
        raise ValueError("the riccati backend needs an input constraint "
                         "matrix of full column rank")
    monkeypatch.setattr(single_shooting, "RiccatiBackend", no_riccati_form)
    mpc, _ = _quadrotor(horizon=4)
    nlp = SingleShootingBackend(mpc.qp, "ipopt")
    assert nlp.start == "plan"
    z = np.zeros(mpc.qp.n)
    assert nlp.start_point(z) is z
