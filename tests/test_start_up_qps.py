"""The polytope active set at the thesis' overlapping start: held rows
released instead of sent to their opposite limits (`kernels._next_guess`),
the change of variables per held-row pattern, and the QPs of the
quadrotor's start-up solved exactly without the interior point."""

import numpy as np
import pytest

from bearing_formation.systems.mpc.follower import WarmStart
from bearing_formation.systems.mpc.kernels import (
    _cached_change_of_variables,
    _next_guess,
    _stage_change_of_variables,
    polytope_active_set_solve,
    riccati_factor,
)

# Two inputs, three rows: a box and their sum (dependent once both held).
C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
LOWER = np.array([[0.0, 0.0, -np.inf]])
UPPER = np.array([[1.0, 1.0, 1.5]])


def _scratch(nu):
    return (np.zeros((nu, nu)), np.zeros((nu, nu)), np.zeros((nu, nu)),
            np.zeros((1, nu)))


def _next(du, mu, state, upper=UPPER):
    guess = np.array([state], dtype=np.int8)  # replaced in place
    rows = np.zeros((1, 2), dtype=np.int64)
    counts = np.zeros(1, dtype=np.int64)
    same = _next_guess(C, np.array([du], dtype=float),
                       np.array([mu], dtype=float), LOWER, upper, guess,
                       rows, counts, _scratch(2), np.zeros(3, dtype=np.int8))
    return same, guess[0].tolist(), counts[0]


def test_a_held_row_of_the_wrong_sign_is_released_not_sent_across():
    # Held at its upper limit with a multiplier far below minus the
    # limits' width: the first-guess rule (mu + value - lower < 0) would
    # hold it at the lower limit; the next guess releases it.
    same, guess, _ = _next([1.0, 0.5], [-5.0, 0.0, 0.0], [1, 0, 0])
    assert guess == [0, 0, 0] and not same
    same, guess, _ = _next([0.0, 0.5], [5.0, 0.0, 0.0], [-1, 0, 0])
    assert guess == [0, 0, 0] and not same
    # Right signs stay held; a free row past a limit is held there.
    same, guess, _ = _next([1.0, -0.2], [2.0, 0.0, 0.0], [1, 0, 0])
    assert guess == [1, -1, 0] and not same
    same, guess, _ = _next([1.0, 0.3], [2.0, 0.0, 0.0], [1, 0, 0])
    assert guess == [1, 0, 0] and same


def test_a_dependent_row_released_within_its_limits_is_settled():
    # Both box rows held at 1: the sum row (2) passes its limit (1.5) but
    # depends on them and is released: the same guess, yet no KKT point.
    same, guess, count = _next([1.0, 1.0], [1.0, 1.0, 0.0], [1, 1, 0])
    assert guess == [1, 1, 0] and count == 2 and not same
    # Held at 0.75 each the sum row meets its limit (rounding puts it a
    # hair above): released, within 1e-9, the guess reproduced (compared
    # raw it never would be, and the active set would cycle).
    same, guess, count = _next([0.75, 0.75 + 1e-15], [1.0, 1.0, 0.0],
                               [1, 1, 0], upper=np.array([[0.75, 0.75, 1.5]]))
    assert guess == [1, 1, 0] and count == 2 and same


def test_the_change_of_variables_is_the_same_from_the_pattern_memory():
    rng = np.random.default_rng(4)
    rotor = rng.normal(size=(4, 4))
    rows_C = np.vstack([rotor, np.eye(4)[:3]])
    keys = np.full(3, -1, dtype=np.int64)  # fewer slots than patterns
    inverses = np.empty((3, 4, 4))
    patterns = [[0], [0, 2], [1, 2, 3], [0], [4, 5], [0, 2], [1, 6],
                [0, 1, 2, 3], [0, 2]]
    for pattern in patterns:
        rows = np.array(pattern + [0] * (4 - len(pattern)), dtype=np.int64)
        expected, cached = np.empty((4, 4)), np.empty((4, 4))
        _stage_change_of_variables(rows_C, rows, len(pattern), _scratch(4),
                                   expected)
        _cached_change_of_variables(rows_C, rows, len(pattern), _scratch(4),
                                    keys, inverses, cached)
        np.testing.assert_array_equal(cached, expected)
        # Its first rows' inverse image: the held rows become entries.
        M = np.linalg.inv(cached)
        np.testing.assert_allclose(M[:len(pattern)], rows_C[pattern],
                                   atol=1e-12)
    assert np.all(keys != -1)


@pytest.fixture(scope="module")
def climbing_qp():
    """The quadrotor's QP with the leader climbing at 3 m/s: its rotors
    bind at 20 of 30 stages; the first-guess rule swung rows between
    their limits and cycled (the QP went to the interior point)."""
    from test_mpc import _cycling_quadrotor_qp
    return _cycling_quadrotor_qp()


def _kernel_arguments(backend):
    backend._prepare()
    return (*backend._blocks, *backend._stage_vectors()[:4], backend.C,
            *backend._stage_vectors()[4:])


def test_the_climbing_qp_settles_by_the_active_set_exactly(climbing_qp):
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    from bearing_formation.systems.mpc.solvers import DrakeQpBackend
    qp = climbing_qp
    backend, warm = RiccatiBackend(qp), WarmStart()
    result = backend.solve(qp.z_bar, None, warm)
    assert result.success
    assert backend.path == {"free": 0, "active": 1, "interior_point": 0,
                            "clarabel": 0}
    # KKT to rounding: feasible, the held rows' multipliers of the right
    # sign, the gradient through the dynamics minus C^T mu zero.
    args = _kernel_arguments(backend)
    Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects, C_rows, lower, upper = \
        args
    N, nu = gu.shape
    free = np.ones((N, nu), dtype=bool)
    dx, du, mu, iterations, converged, _, _ = polytope_active_set_solve(
        *args, np.zeros((N, C_rows.shape[0])), 30,
        riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free), True)
    assert converged and iterations >= 2
    values = du @ C_rows.T
    scale = 1.0 + np.abs(values).max()
    assert np.all(values <= upper + 1e-10 * scale)
    assert np.all(values >= lower - 1e-10 * scale)
    at_upper = np.isclose(values, upper, rtol=0, atol=1e-10 * scale)
    at_lower = np.isclose(values, lower, rtol=0, atol=1e-10 * scale)
    assert np.all(mu[at_upper] >= 0.0) and np.all(mu[at_lower] <= 0.0)
    assert np.all(mu[~(at_upper | at_lower)] == 0.0)
    assert np.count_nonzero(mu) > 0
    from bearing_formation.systems.mpc.kernels import (_cost_gradients,
                                                        adjoint_sweep)
    reduced = adjoint_sweep(Ad, Bd, *_cost_gradients(Hxx, Hxu, Huu, HN, gx,
                                                     gu, dx, du))
    gradient_scale = 1.0 + np.abs(reduced).max()
    np.testing.assert_allclose(reduced + mu @ C_rows, 0.0,
                               atol=1e-10 * gradient_scale)
    # The backend's solution is this one, and Clarabel's within its own
    # accuracy (about 3e-6 here).
    z = qp.z_bar + np.concatenate([dx.ravel(), du.ravel()])
    np.testing.assert_array_equal(result.z, z)
    clarabel = DrakeQpBackend(qp, "clarabel").solve(qp.z_bar, None)
    np.testing.assert_allclose(result.z, clarabel.z, atol=1e-5)


def test_the_climbing_qp_warm_started_from_its_shifted_self_settles(
        climbing_qp):
    """Warm-started from its own multipliers it settles at once; from
    multipliers of the wrong sign on every held row (a guess far off) the
    next guesses release them and it still settles, to the same
    solution."""
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    backend = RiccatiBackend(climbing_qp)
    args = _kernel_arguments(backend)
    N, nc = args[7].shape[0], args[10].shape[0]
    free = np.ones((N, args[1].shape[2]), dtype=bool)
    factor = riccati_factor(*args[:6], free)
    cold = polytope_active_set_solve(*args, np.zeros((N, nc)), 30, factor,
                                     True)
    assert cold[4]
    warm = polytope_active_set_solve(*args, cold[2], 30, factor, True)
    assert warm[4] and warm[3] == 1
    np.testing.assert_array_equal(warm[1], cold[1])
    flipped = polytope_active_set_solve(*args, -1e3 * np.sign(cold[2]), 30,
                                        factor, True)
    assert flipped[4]
    np.testing.assert_allclose(flipped[1], cold[1], rtol=0, atol=1e-12 * (
        1.0 + np.abs(cold[1]).max()))


def test_a_refactor_from_a_stage_is_the_factor_of_the_changed_problem():
    """`riccati_refactor` from the last changed stage gives the factor of
    the changed problem bit for bit (the recursion runs backwards)."""
    from bearing_formation.systems.mpc.kernels import riccati_refactor
    rng = np.random.default_rng(7)
    N, nx, nu = 12, 12, 4  # nx >= BLAS_SIZE: the BLAS congruence
    Ad = np.eye(nx) + 0.05 * rng.normal(size=(N, nx, nx))
    Bd = 0.05 * rng.normal(size=(N, nx, nu))
    Hxx = np.array([np.eye(nx)] * N)
    Hxu = 0.01 * rng.normal(size=(N, nx, nu))
    Huu = np.array([np.eye(nu)] * N)
    free = np.ones((N, nu), dtype=bool)
    factor = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, 2 * np.eye(nx), free)
    # Stages 0-5 change: inputs held and other matrices.
    free[2, 1] = free[5, :2] = False
    Bd2, Huu2 = Bd.copy(), Huu.copy()
    Bd2[3] *= 2.0
    Huu2[4] *= 3.0
    riccati_refactor(Ad, Bd2, Hxx, Hxu, Huu2, free, factor, 5)
    expected = riccati_factor(Ad, Bd2, Hxx, Hxu, Huu2, 2 * np.eye(nx), free)
    for part, whole in zip(factor, expected):
        np.testing.assert_array_equal(part, whole)
    # A held input's rows of Qux and K are zero (written over, not left).
    assert not factor[2][5, :2].any() and not factor[3][2, 1].any()


def _random_lq(rng, N, nx, nu):
    """A random well-conditioned LQ problem: (Ad, Bd, Hxx, Hxu, Huu, HN,
    gx, gu, gap, defects)."""
    Ad = np.eye(nx) + 0.05 * rng.normal(size=(N, nx, nx))
    Bd = 0.05 * rng.normal(size=(N, nx, nu))
    Hxx = np.array([np.eye(nx)] * N)
    Hxu = 0.01 * rng.normal(size=(N, nx, nu))
    Huu = np.array([np.eye(nu)] * N)
    HN = 2 * np.eye(nx)
    gx, gu = rng.normal(size=(N + 1, nx)), rng.normal(size=(N, nu))
    gap, defects = rng.normal(size=nx), 0.1 * rng.normal(size=(N, nx))
    return Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects


def test_the_solve_gives_the_held_multipliers_of_the_adjoint_sweep():
    """`held_riccati_solve`'s multipliers (from the costate P dx + p of its
    forward sweep) are those of an adjoint sweep over the cost's gradients
    at its solution, and its solution is `riccati_solve`'s bit for bit."""
    from bearing_formation.systems.mpc.kernels import (
        _cost_gradients, adjoint_sweep, held_riccati_solve, riccati_solve)
    rng = np.random.default_rng(11)
    N, nx, nu = 15, 12, 4
    Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects = _random_lq(rng, N, nx,
                                                                  nu)
    free = rng.random((N, nu)) < 0.4
    free[3] = True  # a stage with none held
    fixed = np.where(free, 0.0, rng.normal(size=(N, nu)))
    factor = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free)
    dx, du, lam = held_riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed,
                                     gx, gu, gap, defects, True)
    plain = riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap,
                          defects)
    np.testing.assert_array_equal(dx, plain[0])
    np.testing.assert_array_equal(du, plain[1])
    np.testing.assert_array_equal(du[~free], fixed[~free])
    expected = -adjoint_sweep(Ad, Bd, *_cost_gradients(Hxx, Hxu, Huu, HN, gx,
                                                        gu, dx, du))
    expected[free] = 0.0
    assert np.all(lam[free] == 0.0) and np.abs(lam).max() > 0.1
    np.testing.assert_allclose(lam, expected, rtol=0,
                               atol=1e-12 * np.abs(expected).max())
    # Without them: none.
    assert held_riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu,
                              gap, defects, False)[2].shape == (0, nu)


def test_the_box_releases_a_wrong_signed_held_input_not_sent_across():
    """`_next_box_guess`: a held input whose multiplier has the wrong sign
    is released (the first-guess rule would send it to its opposite limit
    once the multiplier exceeds the box's width); a free one past a limit
    is held there; a guess that reproduces itself is settled."""
    from bearing_formation.systems.mpc.kernels import _next_box_guess
    lower, upper = np.array([[-1.0, -1.0, -1.0, -1.0]]), np.ones((1, 4))
    state = np.array([[1, -1, 0, 0]], dtype=np.int8)
    w = np.array([[1.0, -1.0, 1.5, 0.2]])
    lam = np.array([[-5.0, 5.0, 0.0, 0.0]])
    assert not _next_box_guess(w, lam, lower, upper, state)
    assert state.tolist() == [[0, 0, 1, 0]]
    state = np.array([[1, -1, 0, 0]], dtype=np.int8)
    lam = np.array([[2.0, -3.0, 0.0, 0.0]])
    w = np.array([[1.0, -1.0, -0.5, 1.0]])  # at its limit: not past it
    assert _next_box_guess(w, lam, lower, upper, state)
    assert state.tolist() == [[1, -1, 0, 0]]


def test_the_previous_correction_moves_the_first_guess():
    """`_corrected_state`: a release of the previous step at the row's
    stage or up to `CORRECTION_RELEASES` later wins; else the multipliers'
    guess if it holds the row; else a hold at the stage or up to
    `CORRECTION_HOLDS` later (the nearest)."""
    from bearing_formation.systems.mpc.kernels import (
        CORRECTION_HOLDS, CORRECTION_RELEASES, _corrected_state)
    N = 8
    correction = np.zeros((N, 1), dtype=np.int8)
    correction[5, 0] = 2
    for k in range(N):
        released = 5 - CORRECTION_RELEASES <= k <= 5
        assert _corrected_state(np.int8(1), correction, k, 0) == (
            0 if released else 1)
    correction[:] = 0
    correction[3, 0], correction[4, 0] = -1, 1
    for k in range(N):
        expected = -1 if 3 - CORRECTION_HOLDS <= k <= 3 else (
            1 if 4 - CORRECTION_HOLDS <= k <= 4 else 0)
        assert _corrected_state(np.int8(0), correction, k, 0) == expected
        # The multipliers' own hold is kept.
        assert _corrected_state(np.int8(-1), correction, k, 0) == -1


def test_a_qp_from_its_own_correction_settles_to_the_same_solution(
        climbing_qp):
    """The correction a settled solve returns (+1/-1: held at the end, not
    by the first guess; 2: released) moves the first guess of the same QP
    towards its solution: no more iterations, the same solution bit for
    bit (the final active set's factor and solve are the same), and the
    backend keeps it for the next step."""
    from bearing_formation.systems.mpc.kernels import (
        corrected_polytope_active_set_solve, _row_state)
    from bearing_formation.systems.mpc.riccati import RiccatiBackend
    backend = RiccatiBackend(climbing_qp)
    args = _kernel_arguments(backend)
    N, nc = args[7].shape[0], args[10].shape[0]
    C_rows, lower, upper = args[10:]
    factor = backend._no_factor()
    mu = np.zeros((N, nc))
    plain = corrected_polytope_active_set_solve(
        *args, mu, 30, factor, False, np.zeros((N, nc), dtype=np.int8))
    assert plain[4] and plain[3] >= 2
    correction = plain[7]
    first = np.array([[_row_state(C_rows, np.zeros((N, C_rows.shape[1])),
                                  mu, lower, upper, k, i) for i in range(nc)]
                      for k in range(N)])
    final = np.sign(plain[2]).astype(int)
    np.testing.assert_array_equal(
        correction, np.where((final != 0) & (first == 0), final,
                             np.where((final == 0) & (first != 0), 2, 0)))
    assert np.count_nonzero(correction) > 0
    again = corrected_polytope_active_set_solve(*args, mu, 30, factor, False,
                                                correction)
    assert again[4] and again[3] <= plain[3]
    for a, b in zip(again[:3], plain[:3]):
        np.testing.assert_array_equal(a, b)
    warm = WarmStart()
    assert backend.solve(climbing_qp.z_bar, None, warm).success
    kept = warm.solver["correction"]
    assert kept.dtype == np.int8 and kept.shape == (N, nc)


def test_a_sweep_from_the_last_changed_stage_is_the_whole_sweep():
    """`_held_riccati_sweeps` from stage ``top``, its buffers holding the
    sweep of a problem that differs only up to ``top`` (held inputs, their
    values, a gradient), gives `held_riccati_solve` of the changed problem
    bit for bit."""
    from bearing_formation.systems.mpc.kernels import (
        _held_riccati_sweeps, held_riccati_solve, riccati_refactor)
    rng = np.random.default_rng(5)
    N, nx, nu, top = 15, 12, 4, 9
    Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects = _random_lq(rng, N, nx,
                                                                  nu)
    free = rng.random((N, nu)) < 0.5
    fixed = np.where(free, 0.0, rng.normal(size=(N, nu)))
    factor = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free)
    feedforward, affine = np.zeros((N, nu)), np.empty((N + 1, nx))
    _held_riccati_sweeps(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap,
                         defects, True, feedforward, affine, N - 1)
    free[top, :2] = [False, True]
    free[3] = True
    fixed[:top + 1] += 0.5
    fixed[free] = 0.0
    gu[top - 1] += 1.0
    riccati_refactor(Ad, Bd, Hxx, Hxu, Huu, free, factor, top)
    resumed = _held_riccati_sweeps(Ad, Bd, Hxu, Huu, factor, free, fixed, gx,
                                   gu, gap, defects, True, feedforward,
                                   affine, top)
    whole = held_riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu,
                               gap, defects, True)
    for a, b in zip(resumed, whole):
        np.testing.assert_array_equal(a, b)
