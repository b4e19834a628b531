import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.systems.mpc.distance import DistanceEstimator
from bearing_formation.systems.mpc.follower import WarmStart
from bearing_formation.systems.mpc.ocp import rk4_step
from bearing_formation.systems.mpc.quadrotor_follower import (
    QuadrotorFollowerModel,
    QuadrotorFollowerMpc,
)
from bearing_formation.systems.mpc.solvers import DrakeQpBackend, NlpBackend, OsqpBackend
from bearing_formation.systems.mpc.unicycle_follower import (
    UnicycleFollowerModel,
    UnicycleFollowerMpc,
)
from bearing_formation.systems.bearing import bearing


def _random_problem(model, rng, M=4):
    x = rng.normal(size=(M, model.nx)) * 0.3
    x[:, :3] /= np.linalg.norm(x[:, :3], axis=1)[:, None]
    u = rng.normal(size=(M, model.nu)) * 0.3
    if model.nu == 4:
        u[:, 3] = 15.0 + rng.normal(size=M)
    p = {"leader_velocity": rng.normal(size=(M, 3)) * 0.2,
         "distance": np.full((M, 1), 0.6)}
    return x, u, p


def _numeric_jacobian(f, z, eps=1e-6):
    columns = []
    for j in range(z.shape[1]):
        dz = np.zeros(z.shape[1])
        dz[j] = eps
        columns.append((f(z + dz) - f(z - dz)) / (2 * eps))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize("model", [QuadrotorFollowerModel(),
                                   UnicycleFollowerModel()])
def test_prediction_model_jacobians_match_finite_differences(model):
    rng = np.random.default_rng(7)
    x, u, p = _random_problem(model, rng)
    A, B = model.dynamics_jacobians(x, u, p)
    np.testing.assert_allclose(
        A, _numeric_jacobian(lambda z: model.dynamics(z, u, p), x),
        atol=1e-6)
    np.testing.assert_allclose(
        B, _numeric_jacobian(lambda z: model.dynamics(x, z, p), u),
        atol=1e-6)
    # The declared sparsity covers every nonzero.
    assert np.all((np.abs(A) > 0) <= model.A_pattern)
    assert np.all((np.abs(B) > 0) <= model.B_pattern)
    _, Ad, Bd = rk4_step(model, x, u, p, 0.01)
    np.testing.assert_allclose(
        Ad, _numeric_jacobian(lambda z: rk4_step(model, z, u, p, 0.01)[0], x),
        atol=1e-8)
    np.testing.assert_allclose(
        Bd, _numeric_jacobian(lambda z: rk4_step(model, x, z, p, 0.01)[0], u),
        atol=1e-8)


def test_quadrotor_bearing_rate_is_the_spec_formula():
    model = QuadrotorFollowerModel()
    rng = np.random.default_rng(2)
    p_f, p_l = rng.normal(size=3), rng.normal(size=3) + 1
    v_f, v_l = rng.normal(size=3), rng.normal(size=3)
    rpy = np.array([0.1, -0.2, 0.7])
    w = np.array([0.3, -0.1, 0.4])
    g = bearing(p_f, rpy[2], p_l)
    x = np.concatenate([g, v_f, w, rpy])[None]
    d = np.linalg.norm(p_l - p_f)
    f = model.dynamics(x, np.array([[0, 0, 0, 15.0]]),
                       {"leader_velocity": v_l[None],
                        "distance": np.array([[d]])})
    from bearing_formation.systems.bearing import bearing_rate
    from bearing_formation.systems.quadrotor import euler_rates_from_body_rates
    yaw_rate = euler_rates_from_body_rates(rpy, w)[2]
    np.testing.assert_allclose(
        f[0, :3], bearing_rate(p_f, rpy[2], v_f, yaw_rate, p_l, v_l),
        atol=1e-12)


@pytest.mark.parametrize("make_mpc", [
    lambda: QuadrotorFollowerMpc(horizon=5),
    lambda: UnicycleFollowerMpc(horizon=5),
    lambda: UnicycleFollowerMpc(horizon=5,
                                reverse_desired_bearing=(-0.6, -0.6, -0.52915))])
def test_residual_jacobians_match_finite_differences(make_mpc):
    mpc = make_mpc()
    model = mpc.model
    rng = np.random.default_rng(5)
    x, u, _ = _random_problem(model, rng, M=5)
    if model.nx == 12:
        _, _, reference = mpc.problem(
            np.zeros(12), x[0, :3],
            np.concatenate([[0.1, 0.0, 0.02], np.zeros(6), [0, 0, 0, 15.0]]),
            0.5)
    else:
        _, _, reference = mpc.problem(
            np.array([0, 0, 0, 0.2]), x[0, :3],
            np.array([0.05, 0.01, 0.0, 0.0, 0.3]), 2.0, course_rate=0.02)
    r, Jx, Ju = model.stage_residuals(x, u, reference)
    assert r.shape == (5, model.nr)
    np.testing.assert_allclose(
        Jx, _numeric_jacobian(
            lambda z: model.stage_residuals(z, u, reference)[0], x),
        atol=1e-7)
    np.testing.assert_allclose(
        Ju, _numeric_jacobian(
            lambda z: model.stage_residuals(x, z, reference)[0], u),
        atol=1e-7)
    rN, JN = model.terminal_residuals(x[0], reference)
    np.testing.assert_allclose(
        JN, _numeric_jacobian(
            lambda z: np.array([model.terminal_residuals(zi, reference)[0]
                                for zi in z]), x[:1])[0], atol=1e-7)


def _team_plan(name):
    """A team follower MPC, its first problem and a plan near its guess."""
    built = build(get_scenario("team"))
    mpc = built.mpcs[name]
    context = mpc.GetMyContextFromRoot(built.diagram.CreateDefaultContext())
    x0, params, reference = mpc.read_problem(context)
    X, U = mpc._guess(np.zeros(mpc.qp.n + 1), x0, reference)
    rng = np.random.default_rng(3)
    return (mpc, x0, params, reference,
            X + 0.01 * rng.standard_normal(X.shape),
            U + 0.1 * rng.standard_normal(U.shape))


@pytest.mark.parametrize("name", ["uav_follower", "ugv_1"])
@pytest.mark.parametrize("rows", ["far", "near", "none"])
def test_plan_residuals_equal_the_calls_one_by_one(name, rows):
    # A step on kept Jacobians takes rk4's states and the residuals'
    # values from one compiled call: the same bits as the three calls,
    # with the clearance rows far (zeros), near (filled) or absent.
    mpc, _, params, reference, X, U = _team_plan(name)
    model, N, h = mpc.model, mpc.qp.N, mpc.qp.h
    if rows == "none":
        model = model._model
    else:
        reference = model.with_offsets(reference, None)
        reference["clearance_far"] = rows == "far"
        if rows == "near":  # every row positive somewhere
            reference["clearance_bounds"] = np.full_like(
                reference["clearance_bounds"], 0.5)
    x_next, r, rN = model.plan_residuals(X, U, params, reference, h)
    assert np.array_equal(x_next, model.rk4(X[:N], U, params, h, False)[0])
    assert np.array_equal(
        r, model.stage_residuals(X[:N], U, reference, False)[0])
    assert np.array_equal(rN, model.terminal_residuals(X[N], reference)[0])
    if rows != "none":
        filled = np.count_nonzero(r[:, model._model.nr:])
        assert (filled > 0) == (rows == "near")


@pytest.mark.parametrize("name", ["uav_follower", "ugv_1"])
def test_plan_residuals_name_a_plan_of_the_wrong_shape(name):
    mpc, _, params, reference, X, U = _team_plan(name)
    model, h = mpc.model._model, mpc.qp.h
    with pytest.raises(ValueError, match=r"plan states must have shape "
                       rf"\(81, {model.nx}\) for 80 inputs, got \(80,"):
        model.plan_residuals(X[:-1], U, params, reference, h)
    with pytest.raises(ValueError, match=rf"plan inputs must have shape "
                       rf"\(N, {model.nu}\), got \(80, 1\)"):
        model.plan_residuals(X, U[:, :1], params, reference, h)


def test_unicycle_terminal_residuals_name_a_state_of_the_wrong_size():
    mpc, _, _, reference, X, _ = _team_plan("ugv_1")
    with pytest.raises(ValueError, match=r"terminal state must have 4 "
                       r"entries, got shape \(3,\)"):
        mpc.model.terminal_residuals(X[-1, :3], reference)


class _WithoutPlanResiduals:
    """A model as a user may write one: no ``plan_residuals``."""

    plan_residuals = None

    def __init__(self, model):
        self._model = model

    def __getattr__(self, name):
        return getattr(self._model, name)


@pytest.mark.parametrize("name", ["uav_follower", "ugv_1"])
@pytest.mark.parametrize("far", [True, False])
def test_a_model_without_plan_residuals_gives_the_same_kept_step(name,
                                                                 far):
    from bearing_formation.systems.mpc.follower import WarmStart
    mpc, x0, params, reference, X, U = _team_plan(name)
    qp, warm = mpc.qp, WarmStart()
    reference = mpc.model.with_offsets(reference, None)
    reference["clearance_far"] = far
    if not far:  # the rows filled, not zeroed
        reference["clearance_bounds"] = np.full_like(
            reference["clearance_bounds"], 0.5)
    qp.linearize(x0, X, U, params, reference, True, warm)
    qp.linearize(x0, X, U, params, reference, False, warm)
    fused = [a.copy() for a in (qp.q, qp.lower, qp.upper, qp.z_bar)]
    model = qp.model
    qp.model = _WithoutPlanResiduals(model)
    try:
        qp.linearize(x0, X, U, params, reference, False, warm)
    finally:
        qp.model = model
    for got, want in zip(fused, (qp.q, qp.lower, qp.upper, qp.z_bar)):
        assert np.array_equal(got, want)


def _fixed_quadrotor_problem(horizon=10):
    mpc = QuadrotorFollowerMpc(horizon=horizon)
    state = np.zeros(12)
    state[6:9] = [0.1, 0.0, -0.3]
    g = np.array([0.8, 0.3, 0.2])
    message = np.concatenate([[0.1, 0.02, 0.0], np.zeros(6),
                              [0, 0, 0, 14.715]])
    x0, params, reference = mpc.problem(state, g / np.linalg.norm(g),
                                        message, 0.4)
    return mpc, x0, params, reference


def _fixed_unicycle_problem(horizon=10):
    mpc = UnicycleFollowerMpc(horizon=horizon)
    g = np.array([0.3, 0.1, 0.9])
    x0, params, reference = mpc.problem(
        np.array([0, 0, 0, 0.2]), g / np.linalg.norm(g),
        np.array([0.05, 0.01, 0.0, 0.0, 0.0]), 2.5, holding=True)
    return mpc, x0, params, reference


@pytest.mark.parametrize("make", [_fixed_quadrotor_problem,
                                  _fixed_unicycle_problem])
def test_fast_qp_path_matches_drake_mathematical_program(make):
    mpc, x0, params, reference = make()
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    z0 = qp.stack(X, U)
    fast = OsqpBackend(qp, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000) \
        .solve(z0, None)
    P = qp.hessian()

    def objective(z):
        return 0.5 * z @ P @ z + qp.q @ z
    clarabel = DrakeQpBackend(qp, "clarabel").solve(z0, None)
    drake_osqp = DrakeQpBackend(qp, "drake-osqp").solve(z0, None)
    assert fast.success and clarabel.success and drake_osqp.success
    # Interior point (Clarabel) through a MathematicalProgram vs the
    # persistent OSQP workspace: same minimiser.
    np.testing.assert_allclose(fast.z, clarabel.z, atol=1e-3)
    assert objective(fast.z) == pytest.approx(objective(clarabel.z),
                                              rel=1e-8)
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    riccati = RiccatiBackend(qp).solve(z0, None)
    assert riccati.success
    np.testing.assert_allclose(riccati.z, clarabel.z, atol=1e-5)
    # Drake's OsqpSolver stops at a looser tolerance.
    assert objective(drake_osqp.z) == pytest.approx(objective(clarabel.z),
                                                    rel=1e-5)


@pytest.mark.parametrize("make", [_fixed_quadrotor_problem,
                                  _fixed_unicycle_problem])
def test_sqp_to_convergence_agrees_with_the_full_nlp(make):
    mpc, x0, params, reference = make()
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    # The QP of every SQP iteration, solved by an interior point method for
    # accuracy (the OSQP path is checked against it above).
    backend = DrakeQpBackend(qp, "clarabel")
    for _ in range(15):
        qp.linearize(x0, X, U, params, reference)
        result = backend.solve(qp.stack(X, U), None)
        assert result.success
        X, U = qp.split(result.z)
    nlp = NlpBackend(qp, "ipopt").solve(qp.stack(X, U) * 0 + qp.stack(
        *mpc._guess(np.zeros(qp.n + 1), x0, reference)), None, x0, params,
        reference)
    assert nlp.success
    X_nlp, U_nlp = qp.split(nlp.z)
    np.testing.assert_allclose(U, U_nlp, atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(X, X_nlp, atol=1e-5)
    assert qp.cost(X, U, reference) == pytest.approx(
        qp.cost(X_nlp, U_nlp, reference), rel=1e-6)


def _assert_at_least_as_good_as(qp, result, clarabel):
    """The exact active-set solution is at least as good as the interior
    point one, and the two agree."""
    P = qp.hessian()

    def objective(z):
        dz = z - qp.z_bar
        return 0.5 * dz @ P @ dz + qp.q @ dz
    assert objective(result.z) <= objective(clarabel.z) + 1e-9 * abs(
        objective(clarabel.z))
    np.testing.assert_allclose(result.z, clarabel.z, atol=5e-3)


def _saturated_wheels_qp():
    """A unicycle's QP whose wheels sit at their limits: heavy bearing
    terms and the leader ahead and to the left, driving away faster than
    a unicycle can."""
    mpc = UnicycleFollowerMpc(horizon=30, weights={"L": 1e6, "N": 1e6})
    g = np.array([0.9, 0.4, 0.1])
    x0, params, reference = mpc.problem(
        np.array([0, 0, 0, 0.0]), g / np.linalg.norm(g),
        np.array([1.0, 0.0, 0.0, 0.0, 0.0]), 0.5, holding=True)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    return qp


def test_riccati_active_set_matches_clarabel_with_saturated_wheels():
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    qp = _saturated_wheels_qp()
    result = RiccatiBackend(qp).solve(qp.z_bar, None)
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    assert result.success and clarabel.success
    _, U_new = qp.split(result.z)
    wheels = U_new @ qp.model.input_matrix.T
    assert np.max(np.abs(wheels)) == pytest.approx(20.0, abs=1e-9)
    _assert_at_least_as_good_as(qp, result, clarabel)


def test_riccati_hands_an_unsettled_box_active_set_to_the_interior_point():
    """The wheels' box: an active set stopped before it settles (here one
    iteration; in `six-agents` a unicycle whose clearance rows bind for
    seconds cycled) hands the QP to the compiled interior point, whose
    polish gives the exact solution and the multipliers the next step
    starts from."""
    from bearing_formation.systems.mpc.follower import WarmStart
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    qp = _saturated_wheels_qp()
    exact_warm = WarmStart()
    exact = RiccatiBackend(qp).solve(qp.z_bar, None, exact_warm)
    assert exact.success and exact.iterations > 1
    stopped = RiccatiBackend(qp, max_iterations=1)
    warm = WarmStart()
    result = stopped.solve(qp.z_bar, None, warm)
    assert result.success, result.status
    assert stopped.path["interior_point"] == 1
    np.testing.assert_allclose(result.z, exact.z, rtol=0, atol=1e-9 * (
        1.0 + np.abs(exact.z).max()))
    held = warm.solver["multipliers"]
    assert held.shape == (qp.N, qp.model.nu) and np.any(held != 0.0)
    assert "factor" not in warm.solver
    # The active set's own multipliers (sign and scale: its warm start).
    reference_multipliers = exact_warm.solver["multipliers"]
    np.testing.assert_allclose(held, reference_multipliers, rtol=1e-6,
                               atol=1e-9 * np.abs(reference_multipliers).max())

def _unicycle_in_formation(horizon=10):
    """A unicycle follower near its formation: no wheel at its limit."""
    mpc = UnicycleFollowerMpc(horizon=horizon)
    x0, params, reference = mpc.problem(
        np.array([0, 0, 0, 0.05]), mpc.desired_bearing + [0.01, -0.01, 0],
        np.array([0.05, 0.0, 0.0, 0.0, 0.0]), 3.0)
    return mpc, x0, params, reference


@pytest.mark.parametrize("make", [_fixed_quadrotor_problem,
                                  _unicycle_in_formation])
def test_in_formation_one_riccati_solve_is_the_qp_solution(make):
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    mpc, x0, params, reference = make(horizon=20)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    backend = RiccatiBackend(qp)
    result = backend.solve(qp.z_bar, None)
    assert result.success and result.iterations == 1
    assert backend.path == {"free": 1, "active": 0, "interior_point": 0,
                            "clarabel": 0}
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    np.testing.assert_allclose(result.z, clarabel.z, atol=1e-5)


def test_riccati_active_set_matches_clarabel_with_saturated_rotors():
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    mpc = QuadrotorFollowerMpc(horizon=30)
    state = np.zeros(12)
    g = np.array([0.8, 0.3, 0.2])
    # The leader climbs fast: the rotors hit their limits (twice as fast,
    # the active set does not settle: see the interior point test below).
    message = np.concatenate([[1.0, -0.5, 1.5], np.zeros(6),
                              [0, 0, 0, 14.715]])
    x0, params, reference = mpc.problem(state, g / np.linalg.norm(g),
                                        message, 0.4)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    backend = RiccatiBackend(qp)
    result = backend.solve(qp.z_bar, None)
    assert backend.path["active"] == 1 and result.iterations >= 2
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    assert result.success and clarabel.success
    _, U_new = qp.split(result.z)
    # Rows: the four rotors' u_i^2 / w_max^2 in [0, 1], then the box.
    values = U_new @ qp.model.input_matrix.T
    upper = qp.model.input_upper
    lower = qp.model.input_lower
    at_limit = np.isclose(values, upper, atol=1e-9) | np.isclose(
        values, lower, atol=1e-9)
    rotors = at_limit[:, :4].any(axis=1)
    assert rotors.any() and not rotors.all()
    assert np.all(values <= upper + 1e-9) and np.all(values >= lower - 1e-9)
    _assert_at_least_as_good_as(qp, result, clarabel)


def test_failed_solve_applies_the_shifted_previous_plan():
    mpc, x0, params, reference = _fixed_unicycle_problem(horizon=20)
    warm = WarmStart()
    plan = np.zeros(mpc.qp.n + 1)
    command, plan, solved, _ = mpc.step(x0, params, reference, plan, warm)
    assert solved
    _, U = mpc.qp.split(plan[1:])
    good = mpc.backend.solve

    def failing(z, y, warm=None):
        result = good(z, y, warm)
        result.z[:] = np.nan
        return result
    mpc.backend.solve = failing
    command2, plan2, solved2, _ = mpc.step(x0, params, reference, plan,
                                           warm)
    assert not solved2 and warm.duals is None
    np.testing.assert_allclose(command2, U[1])
    assert np.all(np.isfinite(plan2))


@pytest.mark.parametrize("make", [_fixed_unicycle_problem,
                                  _fixed_quadrotor_problem])
@pytest.mark.parametrize("error", [TypeError, ValueError, IndexError,
                                   KeyError, RuntimeError,
                                   np.linalg.LinAlgError])
def test_a_programming_error_in_a_solve_is_raised_not_counted(make, error):
    # (A ValueError is what numpy raises for mismatched shapes.)
    mpc, x0, params, reference = make(horizon=20)

    def broken(z, y, warm=None):
        raise error("a bug, not a failed solve")
    mpc.backend.solve = broken
    with pytest.raises(error, match="a bug"):
        mpc.step(x0, params, reference, np.zeros(mpc.qp.n + 1), WarmStart())


def test_solver_statistics_output_counts_failures_in_a_run():
    built = build(get_scenario("uav-ugv"))
    mpc = built.mpcs["ugv_1"]
    good = mpc.backend.solve
    calls = []

    def fail_from_the_fifth(z, y, warm=None):
        result = good(z, y, warm)
        calls.append(1)
        if len(calls) > 5:
            result.success = False
        return result
    mpc.backend.solve = fail_from_the_fifth
    run = built.simulate(0.012)
    # One warm-up call at Initialize, then 12 steps: calls 6 to 13 fail.
    assert len(calls) == 13
    assert run.mpc_stats["ugv_1"]["solves"] == 12
    assert run.mpc_stats["ugv_1"]["failures"] == 8


@pytest.mark.parametrize("interval, kept", [(10, 1), (1, 0)])
def test_initialize_warms_the_kept_jacobian_linearisation(monkeypatch,
                                                          interval, kept):
    # The warm-up at Initialize loads the kernels a run's steps call, so
    # that none is first loaded inside a timed step: with an interval the
    # kept Jacobians' own (`linearized_plan`) too, by a linearisation
    # without a second solve (OSQP would keep that solve's duals).
    import bearing_formation.systems.mpc.ocp as ocp
    built = build(get_scenario("uav-ugv").with_mpc_settings(
        jacobian_interval=interval))
    mpc = built.mpcs["ugv_1"]
    plans, solves = [], []
    real_plan, real_solve = ocp.linearized_plan, mpc.backend.solve

    def counted_plan(*arguments):
        plans.append(1)
        return real_plan(*arguments)

    def counted_solve(*arguments, **keywords):
        solves.append(1)
        return real_solve(*arguments, **keywords)
    monkeypatch.setattr(ocp, "linearized_plan", counted_plan)
    mpc.backend.solve = counted_solve
    simulator = Simulator(built.diagram)
    built.set_initial_conditions(simulator.get_mutable_context())
    simulator.Initialize()
    assert (len(plans), len(solves)) == (kept, 1)


def test_distance_estimator_converges_under_relative_motion():
    estimator = DistanceEstimator(period=0.001, initial_distance=1.0)
    state = np.array([0.0, 0, 0, 0, 1.0])
    p_f, p_l = np.zeros(3), np.array([2.0, 1.0, 0.5])
    v_f, v_l = np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.15, 0.05])
    heading, heading_rate = 0.3, 0.05
    for k in range(15000):
        g = bearing(p_f, heading, p_l)
        state = estimator.step(state, g, np.append(v_f, heading_rate),
                               heading, v_l)
        p_f = p_f + 0.001 * v_f
        p_l = p_l + 0.001 * v_l
        heading += 0.001 * heading_rate
    true = np.linalg.norm(p_l - p_f)
    assert 1.0 / state[4] == pytest.approx(true, rel=0.02)


def test_distance_estimator_holds_without_excitation():
    estimator = DistanceEstimator(period=0.001, initial_distance=1.3)
    state = np.array([0.0, 0, 0, 0, 1 / 1.3])
    g = np.array([1.0, 0.0, 0.0])
    for _ in range(1000):
        state = estimator.step(state, g, np.zeros(4), 0.0, np.zeros(3))
    assert 1.0 / state[4] == pytest.approx(1.3)


@pytest.mark.parametrize("kwargs, match", [
    ({"weights": {"Q": [1.0]}}, "unknown weight"),
    ({"weights": {"C": [1.0, 2.0]}}, "3 entries"),
    ({"weights": {"F": -1.0}}, "non-negative"),
    ({"period": 0.0}, "period"),
    ({"desired_bearing": (0, 0, 0)}, "nonzero"),
    ({"solver": "cplex"}, "solver"),
    ({"jacobian_interval": 0}, "jacobian_interval"),
])
def test_bad_mpc_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QuadrotorFollowerMpc(horizon=5, **kwargs)


def _unicycle_leader_follower(follower_position, heading, turn_rate,
                              duration, g_star=(0.6, 0.6, 0.52)):
    """A quadrotor leader at 2 m turning at a constant rate and one unicycle
    follower; returns the bearing error over time and the summary."""
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.metrics import _bearings, summarize
    from bearing_formation.diagrams.scenario import (
        AgentSpec,
        MpcSpec,
        ReferenceSpec,
        Scenario,
    )
    from bearing_formation.systems.bearing import normalized_desired_bearing
    scenario = Scenario(
        name="x", description="x",
        reference=ReferenceSpec(turn_rates=((0.0, turn_rate),)),
        agents=[AgentSpec(name="uav_leader", kind="quadrotor", role="leader",
                          position=(0.0, 0.0, 2.0), velocity=(0.05, 0, 0)),
                AgentSpec(name="ugv", kind="unicycle", role="follower",
                          position=follower_position, heading=heading,
                          controller=MpcSpec(leader="uav_leader",
                                             desired_bearing=g_star))])
    run = build(scenario).simulate(duration)
    g = _bearings(run.agents["ugv"].pose, run.agents["uav_leader"].pose)
    g_star = normalized_desired_bearing(g_star, warn=False)
    error = np.linalg.norm(g_star[:, None] - g, axis=0)
    return run.agents["ugv"].times, error, summarize(run)


def _formation_start(g_star, leader_heading):
    """Where a unicycle with heading `leader_heading` sees a leader at
    (0, 0, 2) along g*."""
    from bearing_formation.systems.bearing import rotation_z
    g = rotation_z(leader_heading) @ (np.asarray(g_star) /
                                      np.linalg.norm(g_star))
    p = -g * 2.0 / g[2]
    return (float(p[0]), float(p[1]), 0.0)


@pytest.mark.parametrize("turn_rate", [0.02, -0.02])
def test_unicycle_follower_holds_its_bearing_while_the_leader_turns(
        turn_rate):
    # A converged start (the leader at g*, the headings aligned) while the
    # leader turns at a constant rate from t = 0 (the thesis' turns).
    times, error, summary = _unicycle_leader_follower(
        _formation_start((0.6, 0.6, 0.52), 0.0), 0.0, turn_rate, 4.0)
    assert error[0] < 1e-3
    assert np.max(error[times > 0.5]) < 5e-3
    assert error[-1] < 1e-3
    assert summary["mpc"]["ugv"]["failures"] == 0
    assert summary["agents"]["ugv"]["actuator_peak"] <= 20.0 + 1e-9


@pytest.mark.parametrize("heading", [
    np.pi,              # the leader right behind it (at alpha = -135 deg)
    np.pi / 2,          # the leader abeam, to its right
    -np.pi / 2])        # ... behind on its left
def test_unicycle_follower_brings_a_leader_behind_or_abeam_ahead(heading):
    # At its place in the formation, turned away from the leader.
    times, error, summary = _unicycle_leader_follower(
        _formation_start((0.6, 0.6, 0.52), 0.0), heading, 0.0, 8.0)
    assert error[0] > 0.7
    assert np.max(error[times > 6.0]) < 0.01
    assert summary["mpc"]["ugv"]["failures"] == 0
    assert summary["agents"]["ugv"]["actuator_peak"] <= 20.0 + 1e-9


def test_bearing_inversion_moves_the_bearing_along_its_error_dynamics():
    # Unsaturated, the inversion's (v, w) make rho and alpha decay at the
    # rate k: the bearing rate of the prediction model at (v, w) is the
    # derivative of g_ref at t = 0.
    from bearing_formation.systems.mpc.unicycle_follower import (
        bearing_inversion,
    )
    g = np.array([0.62, 0.55, 0.5])
    g /= np.linalg.norm(g)
    v_l = np.array([0.05, 0.01, 0.002])
    g_star = np.array([0.6, 0.6, 0.52]) / np.linalg.norm([0.6, 0.6, 0.52])
    d, theta, h = 3.9, 0.3, 1e-4
    v, w, g_ref, _, blend = bearing_inversion(
        g, d, theta, v_l, g_star, 1.0, 2, h, 0.4, 0.1, 0.0, True)
    assert blend == 0.0
    assert abs(v) + 0.1 * abs(w) < 0.4
    np.testing.assert_allclose(g_ref[0], g, atol=1e-12)
    rate = UnicycleFollowerModel().dynamics(
        np.append(g, theta)[None], np.array([[v, w]]),
        {"leader_velocity": v_l[None], "distance": np.array([[d]])})[0, :3]
    np.testing.assert_allclose(rate, (g_ref[1] - g_ref[0]) / h, atol=1e-4)


def test_approach_offset_is_the_inversions():
    """The approach latch's offset alone (`approach_offset`) is the one
    `bearing_inversion` computes, to the last bit."""
    from bearing_formation.systems.mpc.unicycle_follower import (
        approach_offset,
        bearing_inversion,
    )
    rng = np.random.default_rng(2)
    g_star = np.array([0.6, 0.6, 0.52]) / np.linalg.norm([0.6, 0.6, 0.52])
    for _ in range(50):
        g = rng.normal(size=3)
        g /= np.linalg.norm(g)
        d, theta, course = rng.uniform(0.5, 5.0), *rng.uniform(-3, 3, 2)
        offset = bearing_inversion(g, d, theta, rng.normal(size=3), g_star,
                                   1.0, 0, 1e-3, 0.4, 0.1, course, False)[3]
        assert approach_offset(g, d, theta, g_star, course) == offset


# ---- the rotor limits as input constraints (SPEC 4.1) ------------------
def _linearized_quadrotor_problem(message, horizon=30):
    """A quadrotor follower at rest with the leader's `message`, its QP
    linearised about the first guess."""
    mpc = QuadrotorFollowerMpc(horizon=horizon)
    g = np.array([0.8, 0.3, 0.2])
    x0, params, reference = mpc.problem(np.zeros(12), g / np.linalg.norm(g),
                                        np.asarray(message, dtype=float), 0.4)
    qp = mpc.qp
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    return mpc, x0, params, reference


def _yawing_leader_problem(horizon=30):
    """The leader spins up in yaw (rates 3 rad/s, tau_z = 1 N m at hover
    thrust): the thesis' box alone would plan tau_z = 1 N m, which needs
    a negative u_1^2 at hover."""
    return _linearized_quadrotor_problem(np.concatenate([
        np.zeros(3), [0.0, 0.0, 3.0], np.zeros(3), [0.0, 0.0, 1.0, 14.715]]),
        horizon)


def _rotor_speeds_squared(U):
    from bearing_formation.systems.quadrotor import QuadrotorParams
    return U @ QuadrotorParams().wrench_mapper_matrix().T


def test_rotor_limits_and_the_box_are_the_input_constraints():
    from bearing_formation.systems.mpc.quadrotor_follower import (
        rotor_limited_inputs,
    )
    from bearing_formation.systems.quadrotor import QuadrotorParams
    params = QuadrotorParams()
    model = QuadrotorFollowerModel(params)
    C, lower, upper = model.input_matrix, model.input_lower, model.input_upper
    square = 1100.0**2
    # Rows 0-3: u_i^2 / w_max^2 in [0, 1]; then tau_x, tau_y in [-1, 1] and
    # T >= 6 N. |tau_z| <= 1 and T <= 28.27 N follow from the rotor limits.
    np.testing.assert_allclose(C[:4] * square, params.wrench_mapper_matrix(),
                               rtol=1e-12)
    np.testing.assert_allclose(C[4:], np.eye(4)[[0, 1, 3]])
    np.testing.assert_allclose(lower, [0, 0, 0, 0, -1, -1, 6])
    np.testing.assert_allclose(upper, [1, 1, 1, 1, 1, 1, np.inf])
    # The rotor limits imply |tau_z| <= 0.848 N m (two rotors at w_max).
    reach = 2 * 5.84e-6 * 0.06 * square
    corners = np.array([[0, 0, reach, 14.715], [0, 0, -reach, 14.715]])
    np.testing.assert_allclose(corners @ C[:4].T,
                               np.clip(corners @ C[:4].T, 0, 1), atol=0.5)
    at_hover = np.array([0.0, 0.0, 1.0, 14.715]) @ C.T
    assert at_hover[:4].min() < 0 and at_hover[:4].max() > 1
    # A box the rotors cannot reach anywhere is kept whole.
    C2, lower2, upper2 = rotor_limited_inputs(
        params, np.array([-0.1, -0.1, -0.1, 10.0]),
        np.array([0.1, 0.1, 0.1, 20.0]))
    assert C2.shape == (8, 4)
    np.testing.assert_allclose(lower2[4:], [-0.1, -0.1, -0.1, 10.0])


def test_the_thesis_box_alone_would_plan_what_the_rotors_cannot_do():
    from bearing_formation.systems.mpc.ocp import MultipleShootingQp
    mpc, x0, params, reference = _yawing_leader_problem()
    box = QuadrotorFollowerModel()
    box.input_matrix = np.eye(4)
    box.input_lower, box.input_upper = box.box_lower, box.box_upper
    qp = MultipleShootingQp(box, mpc.qp.N, mpc.period, mpc.qp.W, mpc.qp.WN)
    X, U = mpc._guess(np.zeros(qp.n + 1), x0, reference)
    qp.linearize(x0, X, U, params, reference)
    result = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    assert result.success
    speeds = _rotor_speeds_squared(qp.split(result.z)[1])
    assert speeds.min() < -1e5 and speeds.max() > 1100.0**2 + 1e5


@pytest.mark.parametrize("solver", ["riccati", "osqp", "clarabel",
                                    "drake-osqp"])
def test_planned_wrench_maps_to_rotor_speeds_within_the_limits(solver):
    from bearing_formation.systems.mpc.solvers import make_backend
    mpc, x0, params, reference = _yawing_leader_problem()
    qp = mpc.qp
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    backend = make_backend(qp, solver)
    if solver == "osqp":
        backend = OsqpBackend(qp, eps_abs=1e-9, eps_rel=1e-9, max_iter=40000)
    result = backend.solve(qp.z_bar, None)
    assert result.success and clarabel.success
    speeds = _rotor_speeds_squared(qp.split(result.z)[1])
    square = 1100.0**2
    # Within [0, w_max^2] (to the backend's tolerance) and at the limits.
    assert speeds.min() >= -1e-4 * square and speeds.max() <= square * (
        1 + 1e-4)
    assert np.isclose(speeds, 0.0, atol=1e-3 * square).any()
    assert np.isclose(speeds, square, rtol=1e-3).any()
    values = qp.split(result.z)[1] @ qp.model.input_matrix.T
    assert np.all(values >= qp.model.input_lower - 1e-4)
    assert np.all(values <= qp.model.input_upper + 1e-4)
    # Every backend finds the same plan.
    atol = 1e-3 if solver == "drake-osqp" else 2e-4
    np.testing.assert_allclose(qp.split(result.z)[1],
                               qp.split(clarabel.z)[1], atol=atol)
    if solver == "riccati":
        assert backend.path == {"free": 0, "active": 1, "interior_point": 0,
                                "clarabel": 0}
        _assert_at_least_as_good_as(qp, result, clarabel)


def _qp_objective(qp):
    def objective(z):  # P holds the upper triangle
        dz, upper = z - qp.z_bar, qp.P_layout.csc()
        return dz @ (upper @ dz) - 0.5 * dz @ (upper.diagonal() * dz) + \
            qp.q @ dz
    return objective


def _cycling_quadrotor_qp():
    # The leader climbs at 3 m/s: the rotors bind at 20 of 30 stages; the
    # active set takes 4 iterations (it cycled before held rows were
    # released instead of sent to their opposite limits); the tests of
    # the hand-off give it `HAND_OFF_BUDGET`.
    mpc, _, _, _ = _linearized_quadrotor_problem(np.concatenate([
        [2.0, -1.0, 3.0], np.zeros(6), [0, 0, 0, 14.715]]))
    return mpc.qp


#: Active-set iterations with which `_cycling_quadrotor_qp` is handed off.
HAND_OFF_BUDGET = 2


def test_riccati_hands_an_unsettled_active_set_to_an_interior_point():
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    from bearing_formation.systems.mpc.solvers import make_backend
    qp = _cycling_quadrotor_qp()
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    objective = _qp_objective(qp)
    # The compiled interior point takes it (no fallback needed), and so
    # does make_backend's backend (Clarabel stays unused).
    for backend in (RiccatiBackend(qp), make_backend(qp, "riccati")):
        backend.POLYTOPE_ITERATIONS = HAND_OFF_BUDGET
        warm = WarmStart()
        result = backend.solve(qp.z_bar, None, warm)
        assert backend.path == {"free": 0, "active": 0, "interior_point": 1,
                                "clarabel": 0}
        assert result.success and result.status == "solved"
        assert result.iterations > 0
        # Polished: the active set from the rows the interior point holds
        # settles, so the result is the active set's (exact) and its
        # multipliers warm-start the next step (Clarabel's accuracy here:
        # about 3e-6).
        np.testing.assert_allclose(result.z, clarabel.z, atol=1e-5)
        # Exact: no worse than Clarabel's (within its own accuracy).
        assert objective(result.z) <= objective(clarabel.z) + 1e-9 * abs(
            objective(clarabel.z))
        values = qp.split(result.z)[1] @ qp.model.input_matrix.T
        assert np.all(values >= qp.model.input_lower - 1e-8)
        assert np.all(values <= qp.model.input_upper + 1e-8)
        multipliers = warm.solver["multipliers"]
        at_upper = np.isclose(values, qp.model.input_upper, atol=1e-9)
        at_lower = np.isclose(values, qp.model.input_lower, atol=1e-9)
        assert np.all(multipliers[~(at_upper | at_lower)] == 0.0)
        assert np.all(multipliers[at_upper] >= 0.0)
        assert np.all(multipliers[at_lower] <= 0.0)
        assert np.count_nonzero(multipliers) > 0


def test_a_qp_handed_off_keeps_the_active_sets_solution():
    """A QP the active set settles in 4 iterations, given fewer, goes to
    the interior point, whose polish gives the same exact solution (other
    counts and path)."""
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    qp = _cycling_quadrotor_qp()
    solutions, paths = [], []
    for budget in (RiccatiBackend.POLYTOPE_ITERATIONS, HAND_OFF_BUDGET):
        backend, warm = RiccatiBackend(qp), WarmStart()
        backend.POLYTOPE_ITERATIONS = budget
        result = backend.solve(qp.z_bar, None, warm)
        assert result.success
        solutions.append(result.z)
        paths.append(dict(backend.path))
    assert paths[0]["active"] == 1 and paths[0]["interior_point"] == 0
    assert paths[1]["interior_point"] == 1
    np.testing.assert_allclose(solutions[1], solutions[0], rtol=0,
                               atol=1e-12 * (1.0 + np.abs(solutions[0]).max()))


def test_a_plan_of_the_wrong_length_raises():
    mpc, x0, params, reference = _linearized_quadrotor_problem(
        np.concatenate([np.zeros(9), [0, 0, 0, 14.715]]), horizon=4)
    for length in (5, mpc.qp.n, mpc.qp.n + 8):
        with pytest.raises(ValueError, match=rf"plan .*\({length},\)"):
            mpc.step(x0, params, reference, np.zeros(length), WarmStart())


def test_a_solution_outside_the_input_limits_is_a_failed_step():
    """A backend's solution beyond the limits (widened by 1e-4) is not
    applied: the step fails and sends the shifted plan's first input."""
    from bearing_formation.systems.mpc.result import (SolveResult,
                                                      SolverFailure)
    mpc, x0, params, reference = _linearized_quadrotor_problem(
        np.concatenate([np.zeros(9), [0, 0, 0, 14.715]]), horizon=4)
    qp = mpc.qp

    class BeyondTheLimits:  # a backend answering too high a thrust
        def solve(self, z_guess, y_guess, warm=None):
            z = np.array(z_guess)
            z[qp.u_offsets[0] + 3] = 1e3
            return SolveResult(z=z, y=None, success=True, iterations=1,
                               status="solved")
    mpc.backend = BeyondTheLimits()
    plan = np.zeros(qp.n + 1)
    command, new_plan, solved, _ = mpc.step(x0, params, reference, plan,
                                            WarmStart())
    assert not solved
    assert command[3] < 1e3 and np.all(command <= mpc._input_box[1])
    with pytest.raises(SolverFailure, match="outside the input bounds"):
        mpc._solve(qp.stack(*mpc._guess(plan, x0, reference)), WarmStart(),
                   x0, params, reference)


def test_riccati_hands_an_unpolished_interior_point_to_clarabel():
    from bearing_formation.systems.mpc.solvers import make_backend
    qp = _cycling_quadrotor_qp()
    backend = make_backend(qp, "riccati")
    # An interior point that never polishes (its error never below 0):
    # the QP goes on to Clarabel, whose held rows are polished in turn.
    backend.POLYTOPE_ITERATIONS = HAND_OFF_BUDGET
    backend.POLISH_TOLERANCE = 0.0
    result = backend.solve(qp.z_bar, None)
    assert backend.path == {"free": 0, "active": 0, "interior_point": 1,
                            "clarabel": 1}
    assert result.success and result.status == "solved"
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    np.testing.assert_allclose(result.z, clarabel.z, atol=1e-5)
    # The same exact solution as the active set's.
    again = make_backend(qp, "riccati").solve(qp.z_bar, None)
    np.testing.assert_allclose(result.z, again.z, atol=1e-12)
    # Without a fallback it is a failed solve.
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    alone = RiccatiBackend(qp)
    alone.POLYTOPE_ITERATIONS = HAND_OFF_BUDGET
    alone.POLISH_TOLERANCE = 0.0
    failed = alone.solve(qp.z_bar, None)
    assert not failed.success and alone.path["clarabel"] == 0


# ---- the fallback catches solver failures only --------------------------
def test_a_solver_failure_raised_by_a_backend_applies_the_shifted_plan():
    from bearing_formation.systems.mpc.result import SolverFailure
    mpc, x0, params, reference = _fixed_quadrotor_problem(horizon=20)
    warm = WarmStart()
    _, plan, solved, _ = mpc.step(x0, params, reference,
                                  np.zeros(mpc.qp.n + 1), warm)
    assert solved
    _, U = mpc.qp.split(plan[1:])

    def failing(z, y, warm=None):
        raise SolverFailure("osqp: data contains NaN")
    mpc.backend.solve = failing
    command, _, solved, _ = mpc.step(x0, params, reference, plan, warm)
    assert not solved
    np.testing.assert_allclose(command, U[1])


@pytest.mark.parametrize("solver", ["riccati", "osqp", "clarabel"])
def test_a_non_finite_problem_is_a_failed_solve(solver):
    from bearing_formation.systems.mpc.solvers import make_backend
    mpc, x0, params, reference = _fixed_quadrotor_problem(horizon=20)
    mpc.backend = make_backend(mpc.qp, solver)
    bad = dict(reference, bearing=np.full((1, 3), np.nan))
    command, plan, solved, _ = mpc.step(x0, params, bad,
                                        np.zeros(mpc.qp.n + 1), WarmStart())
    assert not solved
    assert np.all(np.isfinite(command)) and np.all(np.isfinite(plan))


@pytest.mark.parametrize("kwargs, match", [
    ({"max_torque": 0.0}, "max_torque"),
    ({"min_thrust": float("nan")}, "min_thrust"),
    ({"max_thrust": -1.0}, "max_thrust"),
    ({"min_thrust": 30.0}, "min_thrust 30.0"),
])
def test_bad_quadrotor_input_limits_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QuadrotorFollowerModel(**kwargs)


def test_riccati_imports_nothing_of_the_other_backends():
    import subprocess
    import sys
    code = ("import sys; import bearing_formation.systems.mpc.riccati; "
            "print('bearing_formation.systems.mpc.solvers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "False"


def test_flop_count_adds_up_and_grows_with_the_horizon():
    from bearing_formation.systems.mpc.ocp import flop_counts, flops_per_step
    short = flop_counts(QuadrotorFollowerMpc(horizon=40).qp)
    full = flop_counts(QuadrotorFollowerMpc(horizon=80).qp)
    parts = ("sensitivities", "gauss_newton", "factor", "solve")
    np.testing.assert_allclose(sum(full[p] for p in parts), full["total"])
    for part in ("sensitivities", "factor", "solve"):
        np.testing.assert_allclose(full[part], 2 * short[part])
    # The Riccati factor of nx = 12, nu = 4: the congruence [B A]^T S [B A]
    # by BLAS alone is 2 nx^2 nz + 2 nz^2 nx a stage, the rest (inverse, K,
    # Qux^T K) about 2 kFLOP.
    congruence = 2 * 12**2 * 16 + 2 * 16**2 * 12
    assert 80 * congruence / 1e6 < full["factor"] < 80 * (
        congruence + 2.5e3) / 1e6
    assert flops_per_step(QuadrotorFollowerMpc().qp) == full["total"]
    unicycle = flops_per_step(UnicycleFollowerMpc(
        desired_bearing=(0.6, 0.6, 0.529)).qp)
    assert 0 < unicycle < full["total"] / 5


@pytest.mark.parametrize("make", [
    lambda: QuadrotorFollowerMpc(horizon=6),
    lambda: UnicycleFollowerMpc(horizon=6, desired_bearing=(0.6, 0.6, 0.529))])
def test_qp_vectors_and_matrices_are_the_linearisation(make):
    """The compiled assembly of q, the bounds and the Hessian against their
    definitions: J^T W r, the gap and defects, the limits minus C U, and
    the OSQP layout's H = J^T W J + regularisation."""
    mpc = make()
    qp, model, N = mpc.qp, mpc.model, mpc.qp.N
    rng = np.random.default_rng(12)
    x, u, _ = _random_problem(model, rng, M=N + 1)
    X, U = x, u[:N]
    if model.nx == 12:
        x0, params, reference = mpc.problem(
            np.zeros(12), X[0, :3], np.concatenate(
                [[0.1, 0.0, 0.02], np.zeros(6), [0, 0, 0, 15.0]]), 0.5)
    else:
        x0, params, reference = mpc.problem(
            np.array([0, 0, 0, 0.2]), X[0, :3],
            np.array([0.05, 0.01, 0.0, 0.0, 0.3]), 2.0)
    x0 = x0 + 0.01
    qp.linearize(x0, X, U, params, reference)
    X_next, Ad, Bd = rk4_step(model, X[:N], U, params, qp.h)
    r, Jx, Ju = model.stage_residuals(X[:N], U, reference)
    rN, JN = model.terminal_residuals(X[N], reference)
    J = np.concatenate([Jx, Ju], axis=2)
    g = np.einsum("kr,r,krj->kj", r, qp.W, J)
    nx = model.nx
    q = np.concatenate([g[:, :nx].ravel(), JN.T @ (qp.WN * rN),
                        g[:, nx:].ravel()])
    np.testing.assert_allclose(qp.q, q, rtol=1e-12, atol=1e-12)
    equalities = np.concatenate([x0 - X[0], (X_next - X[1:]).ravel()])
    np.testing.assert_allclose(qp.lower[:(N + 1) * nx], equalities,
                               atol=1e-15)
    np.testing.assert_array_equal(qp.upper[:(N + 1) * nx],
                                  qp.lower[:(N + 1) * nx])
    applied = U @ np.asarray(model.input_matrix).T
    np.testing.assert_allclose(qp.lower[(N + 1) * nx:],
                               (model.input_lower - applied).ravel(),
                               atol=1e-12)
    np.testing.assert_allclose(qp.upper[(N + 1) * nx:],
                               (model.input_upper - applied).ravel(),
                               atol=1e-12)
    np.testing.assert_array_equal(qp.z_bar, qp.stack(X, U))
    H = qp.hessian()
    for k in range(N):
        rows = np.r_[qp.x_offsets[k]:qp.x_offsets[k] + nx,
                     qp.u_offsets[k]:qp.u_offsets[k] + model.nu]
        block = J[k].T @ (qp.W[:, None] * J[k]) + \
            qp.REGULARIZATION * np.eye(len(rows))
        np.testing.assert_allclose(H[np.ix_(rows, rows)], block,
                                   rtol=1e-12, atol=1e-12)
    # The residual Jacobians vanish off the declared structure.
    assert np.all(Jx[:, ~model.residual_x_pattern] == 0.0)
    assert np.all(Ju[:, ~model.residual_u_pattern] == 0.0)


def test_quadrotor_bearing_guidance_is_capped_in_speed():
    # k d (g - g*) with a distance (or an estimate of it) of 5 m and g
    # opposite to g*: 10 m/s asked; the follower adds at most 0.3 m/s.
    from bearing_formation.systems.mpc.quadrotor_follower import (
        QuadrotorFollowerMpc)
    mpc = QuadrotorFollowerMpc(horizon=4, bearing_velocity_gain=1.0)
    message = np.zeros(13)
    message[0:3] = [0.1, 0.0, 0.0]
    state = np.zeros(12)
    g_star = mpc.desired_bearing
    _, _, reference = mpc.problem(state, -g_star, message, 5.0)
    added = reference["velocity_reference"][0] - message[0:3]
    assert np.linalg.norm(added) == pytest.approx(mpc.GUIDANCE_SPEED)
    np.testing.assert_allclose(added / np.linalg.norm(added), -g_star)
    # Near g* the law is linear, uncapped.
    g = g_star + np.array([0.01, -0.01, 0.0])
    _, _, reference = mpc.problem(state, g / np.linalg.norm(g), message, 1.0)
    added = reference["velocity_reference"][0] - message[0:3]
    np.testing.assert_allclose(added, g / np.linalg.norm(g) - g_star,
                               atol=1e-12)
