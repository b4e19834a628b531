"""The compiled horizon sweeps against their dense definitions."""

import numpy as np
import pytest

from bearing_formation.systems.mpc.kernels import (
    adjoint_sweep,
    changed_inputs,
    interior_point_solve,
    polytope_active_set_solve,
    riccati_factor,
    riccati_solve,
)

N, NX, NU = 6, 3, 2


@pytest.fixture
def lq():
    rng = np.random.default_rng(11)
    Ad = np.eye(NX) + 0.1 * rng.normal(size=(N, NX, NX))
    Bd = rng.normal(size=(N, NX, NU))
    blocks = []
    for _ in range(N):
        R = rng.normal(size=(NX + NU, NX + NU))
        blocks.append(R @ R.T + 0.5 * np.eye(NX + NU))
    H = np.array(blocks)
    R = rng.normal(size=(NX, NX))
    HN = R @ R.T + np.eye(NX)
    return dict(Ad=Ad, Bd=Bd, Hxx=H[:, :NX, :NX].copy(),
                Hxu=H[:, :NX, NX:].copy(), Huu=H[:, NX:, NX:].copy(), HN=HN,
                gap=rng.normal(size=NX), defects=rng.normal(size=(N, NX)),
                gx=rng.normal(size=(N + 1, NX)), gu=rng.normal(size=(N, NU)),
                rng=rng)


def _rollout(lq, du):
    """dx_0 = gap, dx_{k+1} = Ad_k dx_k + Bd_k du_k + d_k (the definition)."""
    dx = [lq["gap"]]
    for k in range(N):
        dx.append(lq["Ad"][k] @ dx[k] + lq["Bd"][k] @ du[k]
                  + lq["defects"][k])
    return np.array(dx)


def _dense_gamma(Ad, Bd):
    """d dx / d du by explicit products (the definition)."""
    gamma = np.zeros((N + 1, NX, N * NU))
    for k in range(N):
        for j in range(k + 1):
            block = Bd[j]
            for i in range(j + 1, k + 1):
                block = Ad[i] @ block
            gamma[k + 1, :, j * NU:(j + 1) * NU] = block
    return gamma


def test_adjoint_sweep_is_the_transpose_of_the_sensitivities(lq):
    gamma = _dense_gamma(lq["Ad"], lq["Bd"])
    du = lq["rng"].normal(size=(N, NU))
    np.testing.assert_allclose(
        (_rollout(lq, du) - _rollout(lq, np.zeros((N, NU)))).ravel(),
        (gamma @ du.ravel()).ravel(), atol=1e-12)
    # grad = Gamma^T lin_x + lin_u.
    grad = adjoint_sweep(lq["Ad"], lq["Bd"], lq["gx"], lq["gu"])
    expected = np.einsum("kia,ki->a", gamma, lq["gx"]) + lq["gu"].ravel()
    np.testing.assert_allclose(grad.ravel(), expected, atol=1e-12)


def _dense_problem(lq):
    """Hessian and gradient of the LQ cost in du (states eliminated)."""
    Ad, Bd = lq["Ad"], lq["Bd"]
    gamma = _dense_gamma(Ad, Bd)
    free = _rollout(lq, np.zeros((N, NU)))
    H = np.zeros((N * NU, N * NU))
    f = lq["gu"].ravel().copy()
    for k in range(N + 1):
        G = gamma[k]
        Q = lq["HN"] if k == N else lq["Hxx"][k]
        H += G.T @ Q @ G
        f += G.T @ (Q @ free[k] + lq["gx"][k])
        if k < N:
            E = np.zeros((NU, N * NU))
            E[:, k * NU:(k + 1) * NU] = np.eye(NU)
            cross = G.T @ lq["Hxu"][k] @ E
            H += cross + cross.T + E.T @ lq["Huu"][k] @ E
            f += E.T @ (lq["Hxu"][k].T @ free[k])
    return H, f


def _riccati(lq, free, fixed):
    factor = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"],
                            lq["Huu"], lq["HN"], free)
    return riccati_solve(lq["Ad"], lq["Bd"], lq["Hxu"], lq["Huu"], factor,
                         free, fixed, lq["gx"], lq["gu"], lq["gap"],
                         lq["defects"])


def test_riccati_solves_the_unconstrained_problem(lq):
    H, f = _dense_problem(lq)
    free = np.ones((N, NU), dtype=bool)
    dx, du = _riccati(lq, free, np.zeros((N, NU)))
    np.testing.assert_allclose(du.ravel(), np.linalg.solve(H, -f),
                               rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(dx, _rollout(lq, du), atol=1e-12)


def test_riccati_with_held_inputs_solves_the_reduced_problem(lq):
    H, f = _dense_problem(lq)
    free = np.ones((N, NU), dtype=bool)
    free[0, 1] = free[2, :] = free[5, 0] = False
    fixed = np.where(free, 0.0, lq["rng"].normal(size=(N, NU)))
    dx, du = _riccati(lq, free, fixed)
    F, X = free.ravel(), ~free.ravel()
    expected = fixed.ravel().copy()
    expected[F] = np.linalg.solve(H[np.ix_(F, F)],
                                  -(f[F] + H[np.ix_(F, X)] @ expected[X]))
    np.testing.assert_allclose(du.ravel(), expected, rtol=1e-9, atol=1e-10)
    # The multipliers of the held inputs are minus the gradient there.
    gradient = H @ du.ravel() + f
    np.testing.assert_allclose(gradient[F], 0.0, atol=1e-9)


def test_riccati_reports_a_singular_input_hessian(lq):
    with pytest.raises(np.linalg.LinAlgError):
        riccati_factor(lq["Ad"], np.zeros_like(lq["Bd"]), lq["Hxx"],
                       lq["Hxu"] * 0, lq["Huu"] * 0, lq["HN"],
                       np.ones((N, NU), dtype=bool))


def _dense_polytope_qp(lq, C, lower, upper):
    """The LQ problem with lower <= C du_k <= upper, states eliminated,
    solved by Clarabel through a MathematicalProgram (the definition)."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram
    H, f = _dense_problem(lq)
    prog = MathematicalProgram()
    du = prog.NewContinuousVariables(N * NU, "du")
    prog.AddQuadraticCost(H, f, du, is_convex=True)
    for k in range(N):
        prog.AddLinearConstraint(C, lower[k], upper[k],
                                 du[k * NU:(k + 1) * NU])
    result = ClarabelSolver().Solve(prog)
    assert result.is_success()
    return result.GetSolution(du).reshape(N, NU), H, f


def _polytope(lq, C, lower, upper, mu=None, factor=None):
    free = np.ones((N, NU), dtype=bool)
    have = factor is not None
    if factor is None:
        factor = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"],
                                lq["Huu"], lq["HN"], free)
    return polytope_active_set_solve(
        lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"], lq["Huu"], lq["HN"],
        lq["gx"], lq["gu"], lq["gap"], lq["defects"], C, lower, upper,
        np.zeros((N, C.shape[0])) if mu is None else mu, 50, factor, have)


def _weakly_coupled_lq(seed):
    """An LQ problem whose inputs act weakly on the states (the MPC's: 1-ms
    steps). On strongly coupled random ones the primal-dual active set may
    not settle (it is not globally convergent; the backend then hands the
    QP to an interior point method, tested in test_mpc)."""
    rng = np.random.default_rng(seed)
    Hxx, Huu = [], []
    for _ in range(N):
        R = rng.normal(size=(NX, NX))
        Hxx.append(R @ R.T + 0.5 * np.eye(NX))
        R = rng.normal(size=(NU, NU))
        Huu.append(R @ R.T + 0.5 * np.eye(NU))
    R = rng.normal(size=(NX, NX))
    return dict(Ad=np.eye(NX) + 0.1 * rng.normal(size=(N, NX, NX)),
                Bd=0.1 * rng.normal(size=(N, NX, NU)), Hxx=np.array(Hxx),
                Hxu=0.1 * rng.normal(size=(N, NX, NU)), Huu=np.array(Huu),
                HN=R @ R.T + np.eye(NX), gap=rng.normal(size=NX),
                defects=rng.normal(size=(N, NX)),
                gx=rng.normal(size=(N + 1, NX)), gu=rng.normal(size=(N, NU)))


def test_polytope_active_set_solves_the_constrained_problem():
    lq = _weakly_coupled_lq(21)
    # Three rows on two inputs (no box in any variables), one side open.
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    _, unconstrained = _riccati(lq, np.ones((N, NU), dtype=bool),
                                np.zeros((N, NU)))
    scale = np.abs(unconstrained).max()
    lower = np.tile([-0.3 * scale, -np.inf, -0.4 * scale], (N, 1))
    upper = np.tile([0.3 * scale, 0.3 * scale, 0.4 * scale], (N, 1))
    expected, H, f = _dense_polytope_qp(lq, C, lower, upper)
    dx, du, mu, iterations, converged, _, _ = _polytope(lq, C, lower, upper)
    assert converged and iterations >= 2
    values = du @ C.T
    held = np.isclose(values, upper, atol=1e-9) | np.isclose(
        values, lower, atol=1e-9)
    assert held.any() and not held.all()
    assert np.all(values <= upper + 1e-9) and np.all(values >= lower - 1e-9)
    np.testing.assert_allclose(du, expected, atol=1e-6)
    np.testing.assert_allclose(dx, _rollout(lq, du), atol=1e-12)
    # KKT: the cost gradient is -C^T mu per stage, mu >= 0 at an upper
    # limit, <= 0 at a lower one, 0 where no row is held.
    gradient = (H @ du.ravel() + f).reshape(N, NU)
    np.testing.assert_allclose(gradient, -mu @ C, atol=1e-8)
    assert np.all(mu[np.isclose(values, upper, atol=1e-9)] >= -1e-10)
    assert np.all(mu[np.isclose(values, lower, atol=1e-9)] <= 1e-10)
    assert np.all(mu[~held] == 0.0)
    # Warm-started from its own multipliers: the same solution, sooner.
    again = _polytope(lq, C, lower, upper, mu=mu)
    assert again[4] and again[3] < iterations
    np.testing.assert_allclose(again[1], du, atol=1e-10)


def test_polytope_active_set_without_binding_rows_reuses_the_factor(lq):
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, -1.0]])
    lower, upper = np.full((N, 3), -1e6), np.full((N, 3), 1e6)
    free = np.ones((N, NU), dtype=bool)
    factor = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"],
                            lq["Huu"], lq["HN"], free)
    _, du, mu, iterations, converged, returned, have = _polytope(
        lq, C, lower, upper, factor=factor)
    assert converged and iterations == 1 and have
    assert returned[0] is factor[0]  # the cached factor, not a new one
    np.testing.assert_allclose(du, _riccati(lq, free, np.zeros((N, NU)))[1],
                               atol=1e-12)
    assert np.all(mu == 0.0)



def _interior_point(lq, C, lower, upper, polish_tolerance=1e-6):
    return interior_point_solve(
        lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"], lq["Huu"], lq["HN"],
        lq["gx"], lq["gu"], lq["gap"], lq["defects"], C, lower, upper, 25,
        1e-9, polish_tolerance, 5)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("limits", ["box", "polytope"])
def test_interior_point_solves_random_constrained_problems(seed, limits, lq):
    """On random LQ problems (strongly coupled ones too, where the active
    set alone need not settle) the interior point's polished solution is
    the QP's: Clarabel's to its accuracy, no worse in cost, feasible."""
    problem = lq if seed % 2 else _weakly_coupled_lq(100 + seed)
    rng = np.random.default_rng(seed)
    if limits == "box":
        C = np.eye(NU)
    else:  # three rows on two inputs, one side open
        C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, rng.uniform(-1, 1)]])
    _, unconstrained = _riccati(problem, np.ones((N, NU), dtype=bool),
                                np.zeros((N, NU)))
    scale = np.abs(unconstrained).max()
    upper = rng.uniform(0.1, 0.6, size=(N, C.shape[0])) * scale
    lower = -rng.uniform(0.1, 0.6, size=(N, C.shape[0])) * scale
    if limits == "polytope":
        lower[:, 1] = -np.inf
    expected, H, f = _dense_polytope_qp(problem, C, lower, upper)
    dx, du, mu, iterations, _, polished = _interior_point(problem, C, lower,
                                                          upper)
    assert polished and 1 <= iterations <= 25
    values = du @ C.T
    held = np.isclose(values, upper, atol=1e-9) | np.isclose(
        values, lower, atol=1e-9)
    assert held.any()
    assert np.all(values <= upper + 1e-9) and np.all(values >= lower - 1e-9)
    # (Clarabel's own accuracy here: about 1e-6; exactness is the KKT
    # check below.)
    np.testing.assert_allclose(du, expected, atol=1e-5)
    np.testing.assert_allclose(dx, _rollout(problem, du), atol=1e-10)

    def objective(u):
        return 0.5 * u.ravel() @ H @ u.ravel() + f @ u.ravel()
    assert objective(du) <= objective(expected) + 1e-9 * abs(
        objective(expected))
    # Exact: the cost gradient is -C^T mu (the active set's multipliers).
    gradient = (H @ du.ravel() + f).reshape(N, NU)
    np.testing.assert_allclose(gradient, -mu @ C, atol=1e-8)
    # Without the polish, its own iterate: near the solution, strictly
    # inside the limits, with multipliers of the right signs.
    dx, du, mu, _, converged, polished = _interior_point(
        problem, C, lower, upper, polish_tolerance=0.0)
    assert not polished
    np.testing.assert_allclose(du, expected, atol=1e-4)
    values = du @ C.T
    assert np.all(values < upper) and np.all(values > lower)
    np.testing.assert_allclose(dx, _rollout(problem, du), atol=1e-10)
    assert np.all(mu[np.isclose(values, upper, atol=1e-5)] > 0)
    assert np.all(mu[np.isclose(values, lower, atol=1e-5)] < 0)



def test_interior_point_with_no_row_binding_is_the_unconstrained_solution(lq):
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, -1.0]])
    lower, upper = np.full((N, 3), -1e3), np.full((N, 3), np.inf)
    dx, du, mu, _, _, polished = _interior_point(lq, C, lower, upper)
    free = np.ones((N, NU), dtype=bool)
    assert polished and np.all(mu == 0.0)
    np.testing.assert_allclose(du, _riccati(lq, free, np.zeros((N, NU)))[1],
                               atol=1e-10)


# ---- the linearisation kernels ---------------------------------------

def _rk4_by_numpy(model, x, u, p, h):
    """One RK4 step and its Jacobians by the chain rule in numpy, from the
    model's f and (A, B) (the definition the compiled `rk4` follows)."""
    ks, Js, point = [], [], x
    for c in (0.5 * h, 0.5 * h, h, None):
        k = model.dynamics(point, u, p)
        A, B = model.dynamics_jacobians(point, u, p)
        J = np.concatenate([A, B], axis=2)
        if Js:
            J = J + (h if len(Js) == 3 else 0.5 * h) * (A @ Js[-1])
        ks.append(k)
        Js.append(J)
        if c is not None:
            point = x + c * k
    x_next = x + h / 6.0 * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
    J = h / 6.0 * (Js[0] + 2 * Js[1] + 2 * Js[2] + Js[3])
    nx = x.shape[1]
    return x_next, J[:, :, :nx] + np.eye(nx), J[:, :, nx:]


@pytest.mark.parametrize("kind", ["quadrotor", "unicycle"])
def test_compiled_rk4_is_the_chain_rule_through_the_four_stages(kind):
    from bearing_formation.systems.mpc.quadrotor_follower import (
        QuadrotorFollowerModel)
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerModel)
    model = QuadrotorFollowerModel() if kind == "quadrotor" else \
        UnicycleFollowerModel()
    rng = np.random.default_rng(4)
    M = 7
    x = 0.3 * rng.normal(size=(M, model.nx))
    x[:, :3] /= np.linalg.norm(x[:, :3], axis=1)[:, None]
    u = 0.3 * rng.normal(size=(M, model.nu))
    if kind == "quadrotor":
        u[:, 3] += 15.0
    p = {"leader_velocity": 0.2 * rng.normal(size=(M, 3)),
         "distance": np.full((M, 1), 0.6)}
    h = 0.01
    expected = _rk4_by_numpy(model, x, u, p, h)
    for got, want in zip(model.rk4(x, u, p, h, True), expected):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(model.rk4(x, u, p, h, False)[0], expected[0],
                               rtol=1e-14, atol=1e-15)
    # The Jacobians vanish off the declared structure (the products and
    # the QP's sparsity rely on it).
    A, B = model.dynamics_jacobians(x, u, p)
    assert np.all(A[:, ~model.A_pattern] == 0.0)
    assert np.all(B[:, ~model.B_pattern] == 0.0)


def test_generated_rk4_sensitivities_are_up_to_date():
    # The committed module is what the generator writes from the models'
    # current patterns (run `python -m
    # bearing_formation.systems.mpc.generate_rk4` after changing one).
    from bearing_formation.systems.mpc import generate_rk4
    with open(generate_rk4.OUTPUT) as file:
        assert file.read() == generate_rk4.generated_source()


def test_generated_sensitivity_source_covers_the_pattern_only():
    from bearing_formation.systems.mpc.generate_rk4 import sensitivity_source
    pattern = np.array([[1, 0], [1, 1]], dtype=bool)
    source = sensitivity_source("f", pattern, 1)
    # The products over the nonzeros, none over the structural zero.
    assert "a0_0 = w[0]" in source and "a1_0 = w[3]" in source
    assert "a1_1 = w[4]" in source and "a0_1" not in source


def test_generated_sensitivity_is_the_chain_rule_for_any_pattern():
    # The generator on a pattern no model has: the four evaluations give
    # [Ad | Bd] = [I | 0] + h/6 (J_1 + 2 J_2 + 2 J_3 + J_4).
    from bearing_formation.systems.mpc.generate_rk4 import (
        DECORATOR, sensitivity_source)
    rng = np.random.default_rng(7)
    nx, nu, h = 5, 2, 0.05
    pattern = rng.random((nx, nx)) < 0.5
    pattern[-1] = False  # a row without nonzeros
    namespace = {}
    exec("from numba import njit\n" + sensitivity_source(
        "f", pattern, nu).replace(DECORATOR, "@njit"), namespace)
    w = np.zeros(4 * nx * (nx + nu))
    Ad, Bd = np.zeros((2, nx, nx)), np.zeros((2, nx, nu))
    J, S = None, np.zeros((nx, nx + nu))
    for i, (c, weight) in enumerate(((0, 1), (h / 2, 2), (h / 2, 2), (h, 1))):
        A = np.where(pattern, rng.normal(size=(nx, nx)), 0.0)
        F = np.hstack([A, rng.normal(size=(nx, nu))])
        w[:F.size] = F.ravel()
        namespace["f"](i, h, w, Ad, Bd, 1)
        J = F if J is None else F + c * A @ J
        S += weight * J
    np.testing.assert_allclose(Ad[1], np.eye(nx) + h / 6 * S[:, :nx],
                               rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(Bd[1], h / 6 * S[:, nx:], rtol=1e-14,
                               atol=1e-15)
    assert not Ad[0].any() and not Bd[0].any()  # only stage k written


def test_gauss_newton_blocks_are_the_dense_products():
    from bearing_formation.systems.mpc.kernels import (
        gauss_newton, pattern_products)
    rng = np.random.default_rng(8)
    M, nr, nx, nu = 5, 6, 4, 2
    x_pattern = rng.random((nr, nx)) < 0.5
    u_pattern = rng.random((nr, nu)) < 0.5
    Jx = rng.normal(size=(M, nr, nx)) * x_pattern
    Ju = rng.normal(size=(M, nr, nu)) * u_pattern
    r = rng.normal(size=(M, nr))
    W = rng.random(nr)
    W[2] = 0.0  # a row of weight zero (an undirected edge's K, off)
    products = pattern_products(x_pattern, u_pattern, W)
    gx, gu, Hxx, Hxu, Huu = gauss_newton(Jx, Ju, r, W, products, True)
    J = np.concatenate([Jx, Ju], axis=2)
    WJ = W[None, :, None] * J
    H = J.transpose(0, 2, 1) @ WJ
    g = (r[:, None, :] @ WJ)[:, 0]
    np.testing.assert_allclose(np.concatenate([gx, gu], axis=1), g,
                               atol=1e-14)
    np.testing.assert_allclose(Hxx, H[:, :nx, :nx], atol=1e-14)
    np.testing.assert_allclose(Hxu, H[:, :nx, nx:], atol=1e-14)
    np.testing.assert_allclose(Huu, H[:, nx:, nx:], atol=1e-14)
    gradient_only = gauss_newton(Jx, Ju, r, W, products, False)
    np.testing.assert_array_equal(gradient_only[0], gx)
    assert gradient_only[2].shape[0] == 0


def test_riccati_factor_inverts_the_input_hessian_by_cholesky(lq):
    free = np.ones((N, NU), dtype=bool)
    P, Quu_inv, Qux, K = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"],
                                        lq["Hxu"], lq["Huu"], lq["HN"], free)
    for k in range(N):
        S, A, B = P[k + 1], lq["Ad"][k], lq["Bd"][k]
        Quu = lq["Huu"][k] + B.T @ S @ B
        np.testing.assert_allclose(Quu_inv[k], np.linalg.inv(Quu),
                                   rtol=1e-12)
        np.testing.assert_allclose(K[k], -Quu_inv[k] @ Qux[k], atol=1e-12)
        np.testing.assert_allclose(
            P[k], lq["Hxx"][k] + A.T @ S @ A - Qux[k].T @ Quu_inv[k] @ Qux[k],
            rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(P[k], P[k].T)


@pytest.mark.parametrize("nx", [3, 12])  # loops, and BLAS (`BLAS_SIZE`)
def test_riccati_factor_is_the_recursion_over_the_free_inputs(nx):
    rng = np.random.default_rng(5)
    n, nu = 5, 4
    Ad = np.eye(nx) + 0.3 * rng.normal(size=(n, nx, nx))
    Ad[:, 0, 1:] = 0.0  # structural zeros, as in the models' Jacobians
    Bd = rng.normal(size=(n, nx, nu))
    R = rng.normal(size=(n, nx + nu, nx + nu))
    H = R @ R.transpose(0, 2, 1) + np.eye(nx + nu)
    Hxx, Hxu, Huu = H[:, :nx, :nx].copy(), H[:, :nx, nx:].copy(), \
        H[:, nx:, nx:].copy()
    HN = np.eye(nx)
    free = rng.random((n, nu)) > 0.3
    free[0] = True
    P, Quu_inv, Qux, K = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free)
    S = HN
    for k in range(n - 1, -1, -1):
        F = free[k]
        B = Bd[k][:, F]
        Quu = Huu[k][np.ix_(F, F)] + B.T @ S @ B
        Q = Hxu[k][:, F].T + B.T @ S @ Ad[k]
        np.testing.assert_allclose(Quu_inv[k][np.ix_(F, F)],
                                   np.linalg.inv(Quu), rtol=1e-9)
        np.testing.assert_allclose(Qux[k][F], Q, rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(Qux[k][~F], 0.0)
        np.testing.assert_array_equal(K[k][~F], 0.0)
        S = Hxx[k] + Ad[k].T @ S @ Ad[k] - Q.T @ np.linalg.solve(Quu, Q)
        np.testing.assert_allclose(P[k], S, rtol=1e-9, atol=1e-9)
        S = P[k]


def test_changed_inputs_are_the_stage_products():
    rng = np.random.default_rng(8)
    Bd, Hxu = rng.normal(size=(4, 3, 2)), rng.normal(size=(4, 3, 2))
    Huu, T = rng.normal(size=(4, 2, 2)), rng.normal(size=(2, 2))
    Bt, Hxut, Huut = changed_inputs(T, Bd, Hxu, Huu)
    np.testing.assert_allclose(Bt, Bd @ T, atol=1e-14)
    np.testing.assert_allclose(Hxut, Hxu @ T, atol=1e-14)
    np.testing.assert_allclose(Huut, T.T @ Huu @ T, atol=1e-14)


@pytest.mark.parametrize("hessian", [True, False])
def test_linearized_vectors_are_gauss_newton_then_the_qp_vectors(hessian):
    """The fused call equals its parts: `gauss_newton` of the stages and of
    the terminal rows, then `qp_vectors`, bit for bit."""
    from bearing_formation.systems.mpc.kernels import (
        gauss_newton, linearized_vectors, pattern_products, qp_vectors)
    rng = np.random.default_rng(4)
    M, nr, nt, nx, nu, nc = 5, 6, 3, 4, 2, 3
    x_pattern = rng.random((nr, nx)) < 0.6
    u_pattern = rng.random((nr, nu)) < 0.6
    t_pattern = rng.random((nt, nx)) < 0.6
    Jx = rng.normal(size=(M, nr, nx)) * x_pattern
    Ju = rng.normal(size=(M, nr, nu)) * u_pattern
    JN = rng.normal(size=(nt, nx)) * t_pattern
    r, rN = rng.normal(size=(M, nr)), rng.normal(size=nt)
    W, WN = rng.random(nr), rng.random(nt)
    X, U = rng.normal(size=(M + 1, nx)), rng.normal(size=(M, nu))
    X_next, x0 = rng.normal(size=(M, nx)), rng.normal(size=nx)
    C = rng.normal(size=(nc, nu))
    lo, hi = -rng.random(nc), rng.random(nc)
    stage_products = pattern_products(x_pattern, u_pattern, W)
    terminal_products = pattern_products(
        t_pattern, np.zeros((nt, 0), dtype=bool), WN)
    n, m = (M + 1) * nx + M * nu, (M + 1) * nx + M * nc
    q, lower, upper = np.zeros(n), np.zeros(m), np.zeros(m)
    z, Hxx, Hxu, Huu, HN = linearized_vectors(
        x0, X, U, X_next, r, Jx, Ju, rN, JN, W, WN, stage_products,
        terminal_products, hessian, C, lo, hi, q, lower, upper)
    gx, gu, *H = gauss_newton(Jx, Ju, r, W, stage_products, hessian)
    gN, _, HN_ref, _, _ = gauss_newton(JN[None], np.zeros((1, nt, 0)),
                                       rN[None], WN, terminal_products,
                                       hessian)
    q2, lower2, upper2 = np.zeros(n), np.zeros(m), np.zeros(m)
    z2 = qp_vectors(x0, X, U, X_next, gx, gu, gN[0], C, lo, hi, q2, lower2,
                    upper2)
    for a, b in zip((z, q, lower, upper, Hxx, Hxu, Huu, HN),
                    (z2, q2, lower2, upper2, *H, HN_ref)):
        np.testing.assert_array_equal(a, b)
    assert HN.shape[0] == (1 if hessian else 0)


def test_shifted_plan_drops_the_first_stage_and_repeats_the_last():
    from bearing_formation.systems.mpc.kernels import shifted_plan
    N, nx, nu = 4, 3, 2
    X = np.arange((N + 1) * nx, dtype=float).reshape(N + 1, nx)
    U = -np.arange(N * nu, dtype=float).reshape(N, nu)
    plan = np.concatenate([[1.0], X.ravel(), U.ravel()])
    X2, U2 = shifted_plan(plan, N, nx, nu)
    np.testing.assert_array_equal(X2, np.vstack([X[1:], X[-1:]]))
    np.testing.assert_array_equal(U2, np.vstack([U[1:], U[-1:]]))


def test_stacked_solution_and_finite():
    from bearing_formation.systems.mpc.kernels import (
        finite, stacked_solution)
    z_bar = np.arange(7.0)
    dX, du = np.ones((2, 2)), np.full((1, 3), 2.0)
    z, ok, held = stacked_solution(z_bar, dX, du, np.zeros((1, 4)))
    np.testing.assert_array_equal(z, z_bar + [1, 1, 1, 1, 2, 2, 2])
    assert ok and not held and finite(dX, du)
    du[0, 1] = np.inf
    z, ok, held = stacked_solution(z_bar, dX, du, np.eye(2))
    assert not ok and held and not finite(dX, du)


@pytest.mark.parametrize("seed", range(5))
def test_change_of_variables_holds_the_rows_and_completes_them(seed):
    """M (whose inverse the kernel returns) has the held rows first and an
    orthonormal completion orthogonal to them after; `_small_inverse` is
    numpy's inverse."""
    from bearing_formation.systems.mpc.kernels import (
        _independent_rows, _small_inverse, _stage_change_of_variables)
    rng = np.random.default_rng(seed)
    nc, nu = 6, 4
    C = rng.normal(size=(nc, nu))
    C[3] = C[0] + C[1]  # depends on rows held before it: skipped
    state = np.zeros((1, nc), dtype=np.int8)
    state[0, [0, 1, 3]] = 1
    rows = np.zeros(nu, dtype=np.int64)
    count = _independent_rows(C, state, 0, rows, np.zeros((nu, nu)),
                              np.zeros(nu))
    assert count == 2 and list(rows[:2]) == [0, 1] and state[0, 3] == 0
    scratch = (np.zeros((nu, nu)), np.zeros((nu, nu)), np.zeros((nu, nu)),
               np.zeros((1, nu)))
    inverse = np.empty((nu, nu))
    _stage_change_of_variables(C, rows, count, scratch, inverse)
    M = np.linalg.inv(inverse)
    np.testing.assert_allclose(M[:2], C[:2], atol=1e-12)
    np.testing.assert_allclose(M[2:] @ C[:2].T, 0.0, atol=1e-12)
    np.testing.assert_allclose(M[2:] @ M[2:].T, np.eye(2), atol=1e-12)
    A = rng.normal(size=(nu, nu))
    out = np.empty((nu, nu))
    _small_inverse(A, np.empty((nu, nu)), out)
    np.testing.assert_allclose(out, np.linalg.inv(A), rtol=1e-10,
                               atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        _small_inverse(np.ones((nu, nu)) * 0.0, np.empty((nu, nu)), out)


def test_free_riccati_solve_is_the_general_sweep(lq):
    """With every input free `riccati_solve` takes its own sweep: the same
    as the general one with a held input whose value is the free
    solution's (the minimiser does not move)."""
    factor = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"],
                            lq["Huu"], lq["HN"], np.ones((N, NU), bool))
    free = np.ones((N, NU), dtype=bool)
    args = (lq["gx"], lq["gu"], lq["gap"], lq["defects"])
    dx, du = riccati_solve(lq["Ad"], lq["Bd"], lq["Hxu"], lq["Huu"], factor,
                           free, np.zeros((N, NU)), *args)
    held = free.copy()
    held[2, 1] = False
    held_factor = riccati_factor(lq["Ad"], lq["Bd"], lq["Hxx"], lq["Hxu"],
                                 lq["Huu"], lq["HN"], held)
    dx2, du2 = riccati_solve(lq["Ad"], lq["Bd"], lq["Hxu"], lq["Huu"],
                             held_factor, held, du, *args)
    np.testing.assert_allclose(dx2, dx, atol=1e-10)
    np.testing.assert_allclose(du2, du, atol=1e-10)
