"""Compiled (numba) sweeps over the horizon for the follower MPCs' QP.

Every MPC step needs a few recursions along the N stages of the plan; in
numpy each stage costs a Python iteration (about 1 us per small matrix
product), in compiled loops the whole sweep costs a few microseconds. All
kernels take float64 C-contiguous arrays:

* ``Ad (N, nx, nx)``, ``Bd (N, nx, nu)``: the discrete dynamics Jacobians;
* the linearised dynamics dx_{k+1} = Ad_k dx_k + Bd_k du_k + d_k.

`stage_arrays` turns a prediction model's (x, u, params) into the
contiguous arrays its compiled functions take.
"""

import numpy as np
from numba import njit

#: States from which `riccati_factor` calls BLAS for its products with the
#: cost-to-go (about 0.3 us a call; loops win below).
BLAS_SIZE = 8

def stage_arrays(x, u, params):
    """(x, u, leader velocity (K, 3), distance (K,)) as contiguous float
    arrays; K is M (per stage) or 1 (held over the horizon, see `stage`)."""
    return (np.ascontiguousarray(x, dtype=float),
            np.ascontiguousarray(u, dtype=float),
            np.ascontiguousarray(params["leader_velocity"], dtype=float),
            np.ascontiguousarray(params["distance"][:, 0], dtype=float))


def plan_states(X, U, nx, nu):
    """The plan's states X as a contiguous float array (N+1, nx) for the
    inputs U (N, nu); raises ValueError naming a shape that does not fit
    (the kernels index unchecked)."""
    X = np.ascontiguousarray(X, dtype=float)
    shape = np.shape(U)
    if len(shape) != 2 or shape[1] != nu:
        raise ValueError(f"plan inputs must have shape (N, {nu}), got "
                         f"{shape}")
    if X.shape != (shape[0] + 1, nx):
        raise ValueError(f"plan states must have shape ({shape[0] + 1}, "
                         f"{nx}) for {shape[0]} inputs, got {X.shape}")
    return X


@njit(cache=True)
def stage(values, k):
    """Entry k of per-stage values, or their one entry held over the
    horizon (parameters and references come either way)."""
    return values[k] if values.shape[0] > 1 else values[0]


def pattern_products(x_pattern, u_pattern, weights):
    """The products Gauss-Newton forms over the residual rows' structural
    nonzeros (boolean x_pattern (nr, nx), u_pattern (nr, nu)), as int64
    lists for `gauss_newton`: [row, column] of gx and of gu, [row, a, b] of
    Hxx, Hxu and Huu, in row order, rows of zero weight (nr,) left out.
    One flat loop a list: loops over each row's few nonzeros cost a
    mispredicted branch each."""
    x_pattern = np.asarray(x_pattern, dtype=bool)
    u_pattern = np.asarray(u_pattern, dtype=bool)
    lists = ([], [], [], [], [])
    for q in np.nonzero(np.asarray(weights) != 0.0)[0]:
        xs, us = np.nonzero(x_pattern[q])[0], np.nonzero(u_pattern[q])[0]
        for lst, entries in zip(lists, (
                [(q, c) for c in xs], [(q, c) for c in us],
                [(q, a, b) for a in xs for b in xs],
                [(q, a, b) for a in xs for b in us],
                [(q, a, b) for a in us for b in us])):
            lst += entries
    return tuple(np.array(lst, dtype=np.int64).reshape(-1, width)
                 for lst, width in zip(lists, (2, 2, 3, 3, 3)))


@njit(cache=True)
def gauss_newton(Jx, Ju, r, W, products, hessian):
    """The Gauss-Newton blocks of the stage costs 1/2 sum_r W_r r_r^2:
    g = J^T W r per stage (gx (M, nx), gu (M, nu)) and, with ``hessian``,
    H = J^T W J (Hxx (M, nx, nx), Hxu (M, nx, nu), Huu (M, nu, nu); none
    without), over the residual rows' structural nonzeros
    (`pattern_products` of W's rows: a row of zero weight adds nothing)."""
    M, nr, nx = Jx.shape
    nu = Ju.shape[2]
    K = M if hessian else 0
    gx, gu = np.zeros((M, nx)), np.zeros((M, nu))
    Hxx, Hxu = np.zeros((K, nx, nx)), np.zeros((K, nx, nu))
    Huu = np.zeros((K, nu, nu))
    x_list, u_list, xx_list, xu_list, uu_list = products
    for k in range(M):
        for n in range(x_list.shape[0]):
            q, c = x_list[n, 0], x_list[n, 1]
            gx[k, c] += r[k, q] * (W[q] * Jx[k, q, c])
        for n in range(u_list.shape[0]):
            q, c = u_list[n, 0], u_list[n, 1]
            gu[k, c] += r[k, q] * (W[q] * Ju[k, q, c])
        if not hessian:
            continue
        for n in range(xx_list.shape[0]):
            q, a, b = xx_list[n, 0], xx_list[n, 1], xx_list[n, 2]
            Hxx[k, a, b] += Jx[k, q, a] * (W[q] * Jx[k, q, b])
        for n in range(xu_list.shape[0]):
            q, a, b = xu_list[n, 0], xu_list[n, 1], xu_list[n, 2]
            Hxu[k, a, b] += Jx[k, q, a] * (W[q] * Ju[k, q, b])
        for n in range(uu_list.shape[0]):
            q, a, b = uu_list[n, 0], uu_list[n, 1], uu_list[n, 2]
            Huu[k, a, b] += Ju[k, q, a] * (W[q] * Ju[k, q, b])
    return gx, gu, Hxx, Hxu, Huu


@njit(cache=True)
def qp_vectors(x0, X, U, X_next, gx, gu, gN, C, input_lower, input_upper,
               q, lower, upper):
    """Writes the deviation QP's vectors about the plan (X (N+1, nx),
    U (N, nu)) in place: q = [gx; gN; gu]; the gap dx_0 = x0 - X_0 and the
    defects F(X_k, U_k) - X_{k+1} (X_next the F) as equalities; the input
    limits minus C U_k. Returns the plan stacked [X; U]."""
    N, nx = X_next.shape
    nu, nc = U.shape[1], C.shape[0]
    offset = (N + 1) * nx
    z = np.empty(offset + N * nu)
    for i in range(nx):
        lower[i] = upper[i] = x0[i] - X[0, i]
        q[N * nx + i] = gN[i]
        z[N * nx + i] = X[N, i]
    for k in range(N):
        for i in range(nx):
            q[k * nx + i] = gx[k, i]
            z[k * nx + i] = X[k, i]
            lower[nx + k * nx + i] = upper[nx + k * nx + i] = \
                X_next[k, i] - X[k + 1, i]
        for i in range(nu):
            q[offset + k * nu + i] = gu[k, i]
            z[offset + k * nu + i] = U[k, i]
        for i in range(nc):
            applied = 0.0
            for j in range(nu):
                applied += C[i, j] * U[k, j]
            lower[offset + k * nc + i] = input_lower[i] - applied
            upper[offset + k * nc + i] = input_upper[i] - applied
    return z


@njit(cache=True)
def linearized_vectors(x0, X, U, X_next, r, Jx, Ju, rN, JN, W, WN,
                       stage_products, terminal_products, hessian, C,
                       input_lower, input_upper, q, lower, upper):
    """`gauss_newton` of the stages and of the terminal residuals (rN, JN
    (nr_terminal, nx)), then `qp_vectors` (q, lower, upper written in
    place), in one call: (z_bar, Hxx, Hxu, Huu, HN (1, nx, nx)), the Hessian
    blocks without stages without ``hessian``."""
    gx, gu, Hxx, Hxu, Huu = gauss_newton(Jx, Ju, r, W, stage_products,
                                         hessian)
    nt, nx = JN.shape
    JN3 = np.empty((1, nt, nx))
    JN3[0] = JN
    r3 = np.empty((1, nt))
    r3[0] = rN
    gN, _, HN, _, _ = gauss_newton(JN3, np.zeros((1, nt, 0)), r3, WN,
                                   terminal_products, hessian)
    z = qp_vectors(x0, X, U, X_next, gx, gu, gN[0], C, input_lower,
                   input_upper, q, lower, upper)
    return z, Hxx, Hxu, Huu, HN


@njit(cache=True)
def linearized_plan(x0, X, U, X_next, r, Jx, Ju, rN, JN, W, WN,
                    stage_products, terminal_products, C, input_lower,
                    input_upper, q, lower, upper):
    """`linearized_vectors` without the Hessian (a step on kept
    Jacobians): z_bar alone (its four empty blocks not handed back to
    Python: 1.8 us a step)."""
    return linearized_vectors(x0, X, U, X_next, r, Jx, Ju, rN, JN, W, WN,
                              stage_products, terminal_products, False, C,
                              input_lower, input_upper, q, lower, upper)[0]


@njit(cache=True)
def shifted_plan(plan, N, nx, nu):
    """(X (N+1, nx), U (N, nu)) of the stacked ``plan`` [flag, X, U]
    shifted by one interval, the last stage repeated (new arrays)."""
    X, U = np.empty((N + 1, nx)), np.empty((N, nu))
    offset = 1 + (N + 1) * nx
    for k in range(N + 1):
        source = min(k + 1, N)
        for i in range(nx):
            X[k, i] = plan[1 + source * nx + i]
    for k in range(N):
        source = min(k + 1, N - 1)
        for i in range(nu):
            U[k, i] = plan[offset + source * nu + i]
    return X, U


@njit(cache=True)
def finite(a, b):
    """Whether every entry of the arrays a and b is finite."""
    for value in a.ravel():
        if not np.isfinite(value):
            return False
    for value in b.ravel():
        if not np.isfinite(value):
            return False
    return True


@njit(cache=True)
def stacked_solution(z_bar, dX, du, multipliers):
    """(z_bar + [dX; du] stacked, whether it is finite, whether any
    multiplier is nonzero)."""
    z = np.empty_like(z_bar)
    n = dX.size
    flat_x, flat_u = dX.ravel(), du.ravel()
    ok = True
    for i in range(n):
        z[i] = z_bar[i] + flat_x[i]
        ok = ok and np.isfinite(z[i])
    for i in range(flat_u.size):
        z[n + i] = z_bar[n + i] + flat_u[i]
        ok = ok and np.isfinite(z[n + i])
    held = False
    for value in multipliers.ravel():
        held = held or value != 0.0
    return z, ok, held


@njit(cache=True)
def checked_plan(z, N, nx, C, lower, upper, box_lower, box_upper):
    """A QP solution z = [X; U] checked and taken apart: (0, or 1 when an
    entry is not finite, 2 when some C U_k leaves [lower, upper]; the first
    input within the box [box_lower, box_upper]; the plan [1, z])."""
    nu = C.shape[1]
    plan = np.empty(z.size + 1)
    plan[0] = 1.0
    status = 0
    for i in range(z.size):
        plan[i + 1] = z[i]
        if not np.isfinite(z[i]):
            status = 1
    U = z[(N + 1) * nx:].reshape(N, nu)
    if status == 0 and not within_limits(U, C, lower, upper):
        status = 2
    command = np.empty(nu)
    for j in range(nu):
        command[j] = min(max(U[0, j], box_lower[j]), box_upper[j])
    return status, command, plan


@njit(cache=True)
def shifted_rows(values):
    """The rows of ``values`` (M, K) shifted up by one, the last repeated
    (a new array): a plan's per-stage values moved on one interval."""
    M = values.shape[0]
    out = np.empty_like(values)
    for k in range(M):
        out[k] = values[min(k + 1, M - 1)]
    return out


@njit(cache=True)
def within_limits(U, C, lower, upper):
    """Whether lower <= C U_k <= upper at every stage (U (N, nu))."""
    for k in range(U.shape[0]):
        for i in range(C.shape[0]):
            value = 0.0
            for j in range(U.shape[1]):
                value += C[i, j] * U[k, j]
            if not (lower[i] <= value <= upper[i]):
                return False
    return True


@njit(cache=True)
def adjoint_sweep(Ad, Bd, lin_x, lin_u):
    """Gradient in the inputs of sum_k lin_x_k . dx_k + lin_u_k . du_k
    through the linearised dynamics (reverse mode): lambda_N = lin_x_N,
    lambda_k = lin_x_k + Ad_k^T lambda_{k+1}, grad_k = lin_u_k +
    Bd_k^T lambda_{k+1}. lin_x (N+1, nx), lin_u (N, nu) -> (N, nu)."""
    N, nx, nu = Bd.shape
    grad = np.empty((N, nu))
    adjoint = lin_x[N].copy()
    previous = np.empty(nx)
    for k in range(N - 1, -1, -1):
        for j in range(nu):
            total = lin_u[k, j]
            for i in range(nx):
                total += Bd[k, i, j] * adjoint[i]
            grad[k, j] = total
        for j in range(nx):
            total = lin_x[k, j]
            for i in range(nx):
                total += Ad[k, i, j] * adjoint[i]
            previous[j] = total
        adjoint[:] = previous
    return grad


@njit(cache=True)
def _spd_inverse(Q, out, L, Linv, n):
    """out = Q^-1 for a symmetric positive definite Q, their leading n x n
    blocks (Cholesky, Q = L L^T, then L^-T L^-1; L and Linv scratch of Q's
    shape); raises LinAlgError if a pivot is not positive (Q singular or
    indefinite)."""
    for j in range(n):
        pivot = Q[j, j]
        for m in range(j):
            pivot -= L[j, m] * L[j, m]
        if not pivot > 0.0:
            raise np.linalg.LinAlgError("singular input Hessian")
        L[j, j] = np.sqrt(pivot)
        for i in range(j + 1, n):
            total = Q[i, j]
            for m in range(j):
                total -= L[i, m] * L[j, m]
            L[i, j] = total / L[j, j]
    # Linv = L^-1 (lower triangular), then out = Linv^T Linv.
    for j in range(n):
        Linv[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            total = 0.0
            for m in range(j, i):
                total -= L[i, m] * Linv[m, j]
            Linv[i, j] = total / L[i, i]
    for i in range(n):
        for j in range(i, n):
            total = 0.0
            for m in range(max(i, j), n):
                total += Linv[m, i] * Linv[m, j]
            out[i, j] = total
            out[j, i] = total


@njit(cache=True)
def _add_transposed_product(A, M, out):
    """out += A^T M over the nonzeros of A (rows of M scaled and added:
    axpy, the zeros of the dynamics Jacobians skipped)."""
    for n in range(A.shape[0]):
        for i in range(A.shape[1]):
            a = A[n, i]
            if a != 0.0:
                for j in range(M.shape[1]):
                    out[i, j] += a * M[n, j]


@njit(cache=True)
def riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free):
    """Riccati recursion of the linear-quadratic problem
    min sum_k 1/2 [dx; du]^T H_k [dx; du] + ... s.t. the linearised
    dynamics, with the inputs where ``free`` (N, nu) is False held fixed:
    P_N = HN and, backwards, over the free inputs F of stage k,

        Quu = Huu_FF + B_F^T P B_F,  Qux = Hxu_F^T + B_F^T P A,
        P_k = Hxx_k + A^T P A - Qux^T Quu^-1 Qux.

    A fixed input's row of Qux and K is zero and its block of Quu the
    identity. Returns P (N+1, nx, nx), Quu^-1 (N, nu, nu), Qux (N, nu, nx)
    and K = -Quu^-1 Qux (N, nu, nx). Raises LinAlgError if a Quu is
    singular. The three products with P are the blocks of one congruence
    W = M^T P M, M = [B_F A] (nx x (nu + nx)): two BLAS calls from
    nx = `BLAS_SIZE` (the quadrotor's 12 x 16: 0.6 us a stage, against
    1.4 us of loops over the nonzeros of A and B), loops over M's
    nonzeros below; the stage's scratch is allocated once."""
    N, nx, nu = Bd.shape
    factor = (np.empty((N + 1, nx, nx)), np.empty((N, nu, nu)),
              np.empty((N, nu, nx)), np.empty((N, nu, nx)))
    factor[0][N] = HN
    riccati_refactor(Ad, Bd, Hxx, Hxu, Huu, free, factor, N - 1)
    return factor


@njit(cache=True)
def riccati_refactor(Ad, Bd, Hxx, Hxu, Huu, free, factor, top):
    """`riccati_factor`'s stages ``top`` down to 0, in place into
    ``factor`` (P, Quu^-1, Qux, K), whose P[top + 1] must be the cost-to-go
    of the same problem: the recursion runs backwards, so a change of the
    problem at stages up to ``top`` leaves the later ones as they are."""
    N, nx, nu = Bd.shape
    nz = nu + nx
    P, Quu_inv, Qux, K = factor
    M, SM, W = np.empty((nx, nz)), np.empty((nx, nz)), np.empty((nz, nz))
    Quu, L, Linv = np.empty((nu, nu)), np.zeros((nu, nu)), np.zeros((nu, nu))
    inverse = np.empty((nu, nu))  # the free block's
    inputs = np.empty(nu, dtype=np.int64)  # the free ones
    for k in range(top, -1, -1):
        S, Q, G, Pk = P[k + 1], Qux[k], K[k], P[k]
        Q[:] = 0.0
        G[:] = 0.0
        for n in range(nx):
            for m in range(nu):
                M[n, m] = Bd[k, n, m] if free[k, m] else 0.0
            for j in range(nx):
                M[n, nu + j] = Ad[k, n, j]
        if nx >= BLAS_SIZE:
            np.dot(S, M, SM)
            np.dot(M.T, SM, W)
        else:  # S M = S^T M (S symmetric), then M^T (S M)
            SM[:] = 0.0
            _add_transposed_product(S, M, SM)
            W[:] = 0.0
            _add_transposed_product(M, SM, W)
        nf = 0
        for m in range(nu):
            if free[k, m]:
                inputs[nf] = m
                nf += 1
                for j in range(nx):
                    Q[m, j] = Hxu[k, j, m] + W[m, nu + j]
        # Quu's block of the free inputs inverted (that of the held ones is
        # the identity: the same Cholesky factor without its zeros).
        for a in range(nf):
            for b in range(nf):
                m, j = inputs[a], inputs[b]
                Quu[a, b] = Huu[k, m, j] + W[m, j]
        if nf == nu:  # the usual stage: no scatter
            _spd_inverse(Quu, Quu_inv[k], L, Linv, nu)
        else:
            _spd_inverse(Quu, inverse, L, Linv, nf)
            for m in range(nu):
                for j in range(nu):
                    Quu_inv[k, m, j] = 1.0 if m == j else 0.0
            for a in range(nf):
                for b in range(nf):
                    Quu_inv[k, inputs[a], inputs[b]] = inverse[a, b]
        for m in range(nu):  # K = -Quu^-1 Qux (held rows: zero)
            for n in range(nu):
                if not (free[k, m] and free[k, n]):
                    continue
                c = Quu_inv[k, m, n]
                for j in range(nx):
                    G[m, j] -= c * Q[n, j]
        # P_k = Hxx + A^T S A + Qux^T K, then exactly symmetric.
        for i in range(nx):
            for j in range(nx):
                Pk[i, j] = Hxx[k, i, j] + W[nu + i, nu + j]
        _add_transposed_product(Q, G, Pk)
        for i in range(nx):
            for j in range(i + 1, nx):
                mean = 0.5 * (Pk[i, j] + Pk[j, i])
                Pk[i, j] = mean
                Pk[j, i] = mean


@njit(cache=True)
def riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap,
                  defects):
    """`held_riccati_solve` without the multipliers: (dx, du)."""
    P, Quu_inv, Qux, K = factor
    N, nx, nu = Bd.shape
    all_free = True
    for k in range(N):
        for i in range(nu):
            all_free = all_free and free[k, i]
    if all_free:
        return _free_riccati_solve(Ad, Bd, factor, gx, gu, gap, defects)
    dx, du, _ = held_riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed,
                                   gx, gu, gap, defects, False)
    return dx, du


@njit(cache=True)
def held_riccati_solve(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap,
                       defects, multipliers):
    """The minimiser for gradients gx (N+1, nx), gu (N, nu), dx_0 = gap and
    the defects, with the inputs where ``free`` is False at ``fixed`` (the
    factor must be that of the same ``free``): the fixed inputs enter as
    known defects B_X u_X and gradients Hxu_X u_X, Huu_FX u_X; then one
    backward sweep for the affine terms and one forward sweep. With
    ``multipliers`` the forward sweep also gives the held inputs'
    multipliers, minus the gradient of the cost in them through the
    dynamics: the costate lambda_{k+1} = P_{k+1} dx_{k+1} + p_{k+1} (the
    value function's gradient, p its affine term, kept from the backward
    sweep) in place of an adjoint sweep over the cost's gradients (the
    same in exact arithmetic; at N = 80, nx = 12 with most inputs held
    8 us against 18 for the adjoint sweep).
    Returns (dx (N+1, nx), du (N, nu), multipliers (N, nu), zero for the
    free inputs, or (0, nu) without). `riccati_solve` with every input
    free goes to `_free_riccati_solve`, a copy of these sweeps without the
    tests of ``free``: an edit of the sweeps here belongs there too."""
    N, nx, nu = Bd.shape
    feedforward = np.zeros((N, nu))
    affine = np.empty((N + 1 if multipliers else 0, nx))  # p_k
    return _held_riccati_sweeps(Ad, Bd, Hxu, Huu, factor, free, fixed, gx,
                                gu, gap, defects, multipliers, feedforward,
                                affine, N - 1)


@njit(cache=True)
def _held_riccati_sweeps(Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap,
                         defects, multipliers, feedforward, affine, top):
    """`held_riccati_solve` into the buffers ``feedforward`` (N, nu) and
    ``affine`` (N + 1, nx; (0, nx) without ``multipliers``) with the
    backward sweep from stage ``top`` only: those above it must hold the
    sweep of a problem the same there (the active set's next iterations
    change the stages up to the last changed one)."""
    P, Quu_inv, Qux, K = factor
    N, nx, nu = Bd.shape
    if top == N - 1:
        p = gx[N].copy()
        if multipliers:
            affine[N] = p
    else:
        p = affine[top + 1].copy()
    v = np.empty(nx)
    shifted = np.empty(nx)
    qu = np.empty(nu)
    held = np.empty(nu)  # the stage's fixed inputs, zero where free
    # Products as sums of rows (axpy): no chain of dependent additions.
    # No test of ``free`` in the inner loops (held is zero where free: the
    # same sums, 32 -> 28.5 us at N = 80 with half the inputs held).
    for k in range(top, -1, -1):
        for n in range(nu):
            held[n] = 0.0 if free[k, n] else fixed[k, n]
        for j in range(nx):  # the defect with the held inputs: d + B_X u_X
            total = defects[k, j]
            for n in range(nu):
                total += Bd[k, j, n] * held[n]
            shifted[j] = total
        v[:] = p  # v = P (d + B_X u_X) + p (P symmetric: by rows)
        for j in range(nx):
            c = shifted[j]
            for i in range(nx):
                v[i] += P[k + 1, j, i] * c
        for i in range(nu):
            total = gu[k, i]
            for n in range(nu):
                total += Huu[k, i, n] * held[n]
            qu[i] = total
        for j in range(nx):
            c = v[j]
            for i in range(nu):
                qu[i] += Bd[k, j, i] * c
        for i in range(nu):
            if not free[k, i]:
                qu[i] = 0.0
        for i in range(nu):
            total = 0.0
            for n in range(nu):
                total -= Quu_inv[k, i, n] * qu[n]
            feedforward[k, i] = total
        for i in range(nx):  # p = gx + Hxu_X u_X + Qux^T kff + A^T v
            total = gx[k, i]
            for n in range(nu):
                total += Hxu[k, i, n] * held[n]
                total += Qux[k, n, i] * feedforward[k, n]
            p[i] = total
        for j in range(nx):
            c = v[j]
            for i in range(nx):
                p[i] += c * Ad[k, j, i]
        if multipliers:
            affine[k] = p
    dx = np.empty((N + 1, nx))
    du = np.empty((N, nu))
    lam = np.zeros((N if multipliers else 0, nu))
    costate, gradient = np.empty(nx), np.empty(nu)
    dx[0] = gap
    for k in range(N):
        for i in range(nu):
            if free[k, i]:
                total = feedforward[k, i]
                for j in range(nx):
                    total += K[k, i, j] * dx[k, j]
                du[k, i] = total
            else:
                du[k, i] = fixed[k, i]
        for i in range(nx):
            dx[k + 1, i] = defects[k, i]
        for j in range(nx):
            c = dx[k, j]
            for i in range(nx):
                dx[k + 1, i] += Ad[k, i, j] * c
        for j in range(nu):
            c = du[k, j]
            for i in range(nx):
                dx[k + 1, i] += Bd[k, i, j] * c
        # The held inputs' multipliers: -(gu + Hxu^T dx_k + Huu du_k +
        # B^T lambda_{k+1}) as sums of rows (inline: as a helper's call,
        # reference counts of its arrays, 20 against 12 us at nx = 4).
        any_held = False
        for i in range(nu if multipliers else 0):
            any_held = any_held or not free[k, i]
        if any_held:
            for i in range(nx):
                costate[i] = affine[k + 1, i]
            for j in range(nx):
                c = dx[k + 1, j]
                for i in range(nx):
                    costate[i] += P[k + 1, j, i] * c
            for i in range(nu):
                gradient[i] = gu[k, i]
            for j in range(nx):
                c, e = dx[k, j], costate[j]
                for i in range(nu):
                    gradient[i] += Hxu[k, j, i] * c + Bd[k, j, i] * e
            for j in range(nu):
                c = du[k, j]
                for i in range(nu):
                    gradient[i] += Huu[k, i, j] * c
            for i in range(nu):
                if not free[k, i]:
                    lam[k, i] = -gradient[i]
    return dx, du, lam


@njit(cache=True)
def _free_riccati_solve(Ad, Bd, factor, gx, gu, gap, defects):
    """`riccati_solve` with every input free (the usual step, and every
    interior point iteration): the same operations in the same order
    without the tests of ``free`` in the inner loops (N = 80, nx = 12:
    23.6 against 27.3 us; its forward sweep spelled out again on purpose:
    as a shared helper it took 26.5)."""
    P, Quu_inv, Qux, K = factor
    N, nx, nu = Bd.shape
    feedforward = np.empty((N, nu))
    p = gx[N].copy()
    v = np.empty(nx)
    qu = np.empty(nu)
    for k in range(N - 1, -1, -1):
        S = P[k + 1]
        for i in range(nx):
            v[i] = p[i]
        for j in range(nx):
            c = defects[k, j]
            for i in range(nx):
                v[i] += S[j, i] * c
        for i in range(nu):
            qu[i] = gu[k, i]
        for j in range(nx):
            c = v[j]
            for i in range(nu):
                qu[i] += Bd[k, j, i] * c
        for i in range(nu):
            total = 0.0
            for n in range(nu):
                total -= Quu_inv[k, i, n] * qu[n]
            feedforward[k, i] = total
        for i in range(nx):
            total = gx[k, i]
            for n in range(nu):
                total += Qux[k, n, i] * feedforward[k, n]
            p[i] = total
        for j in range(nx):
            c = v[j]
            for i in range(nx):
                p[i] += c * Ad[k, j, i]
    dx = np.empty((N + 1, nx))
    du = np.empty((N, nu))
    dx[0] = gap
    for k in range(N):
        for i in range(nu):
            total = feedforward[k, i]
            for j in range(nx):
                total += K[k, i, j] * dx[k, j]
            du[k, i] = total
        for i in range(nx):
            dx[k + 1, i] = defects[k, i]
        for j in range(nx):
            c = dx[k, j]
            for i in range(nx):
                dx[k + 1, i] += Ad[k, i, j] * c
        for j in range(nu):
            c = du[k, j]
            for i in range(nx):
                dx[k + 1, i] += Bd[k, i, j] * c
    return dx, du


@njit(cache=True)
def _cost_gradients(Hxx, Hxu, Huu, HN, gx, gu, dx, w):
    """The gradients of the cost at (dx, w) in the states (N+1, nx) and the
    inputs (N, nu), the dynamics ignored."""
    N, nx, nu = Hxu.shape
    lin_x = np.empty((N + 1, nx))
    lin_u = np.empty((N, nu))
    for k in range(N):
        for i in range(nx):
            total = gx[k, i]
            for j in range(nx):
                total += Hxx[k, i, j] * dx[k, j]
            for j in range(nu):
                total += Hxu[k, i, j] * w[k, j]
            lin_x[k, i] = total
        for i in range(nu):
            total = gu[k, i]
            for j in range(nx):
                total += Hxu[k, j, i] * dx[k, j]
            for j in range(nu):
                total += Huu[k, i, j] * w[k, j]
            lin_u[k, i] = total
    for i in range(nx):
        total = gx[N, i]
        for j in range(nx):
            total += HN[i, j] * dx[N, j]
        lin_x[N, i] = total
    return lin_x, lin_u


@njit(cache=True)
def active_set_solve(Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects, lower,
                     upper, lam, max_iterations, cached_free, cached_factor,
                     have_factor):
    """Primal-dual active set on the box lower <= du <= upper (N, nu):
    guess the held inputs from the multipliers lam (warm start), solve the
    reduced problem by `riccati_solve`, read the held inputs' multipliers
    off the gradient, repeat until the guess reproduces itself (each next
    guess by `_next_box_guess`). The factor of ``cached_free`` is reused
    while the free set equals it. Returns (dx, du, lam, iterations,
    converged, free, factor)."""
    N, nx, nu = Bd.shape
    w = np.minimum(np.maximum(np.zeros((N, nu)), lower), upper)
    free = np.ones((N, nu), dtype=np.bool_)
    fixed = np.zeros((N, nu))
    state = np.zeros((N, nu), dtype=np.int8)  # +1 upper, -1 lower, 0 free
    factor, factor_free = cached_factor, cached_free
    dx = np.zeros((N + 1, nx))
    for k in range(N):  # the first guess: multiplier plus distance
        for i in range(nu):
            state[k, i] = 1 if lam[k, i] + (w[k, i] - upper[k, i]) > 0 else (
                -1 if lam[k, i] + (w[k, i] - lower[k, i]) < 0 else 0)
    for iteration in range(1, max_iterations + 1):
        all_free = True
        for k in range(N):
            for i in range(nu):
                free[k, i] = state[k, i] == 0
                fixed[k, i] = upper[k, i] if state[k, i] > 0 else (
                    lower[k, i] if state[k, i] < 0 else 0.0)
                all_free = all_free and free[k, i]
        if not have_factor or not np.array_equal(free, factor_free):
            factor = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN, free)
            factor_free = free.copy()
            have_factor = True
        if all_free:
            dx, w_new = _free_riccati_solve(Ad, Bd, factor, gx, gu, gap,
                                            defects)
            lam_new = np.zeros((N, nu))
        else:
            dx, w_new, lam_new = held_riccati_solve(
                Ad, Bd, Hxu, Huu, factor, free, fixed, gx, gu, gap, defects,
                True)
        w, lam = w_new, lam_new
        if _next_box_guess(w, lam, lower, upper, state):
            return dx, w, lam, iteration, True, factor_free, factor
    return dx, w, lam, max_iterations, False, factor_free, factor


@njit(cache=True)
def _next_box_guess(w, lam, lower, upper, state):
    """`_next_guess` for the box: from the iterate (w, lam) of the guess
    ``state`` (replaced in place) a held input stays held while its
    multiplier has the right sign and is released otherwise, a free one
    is held at the limit it passes (never from one limit to the other).
    Returns whether the guess reproduced itself (a KKT point)."""
    N, nu = w.shape
    same = True
    for k in range(N):
        for i in range(nu):
            old = state[k, i]
            new = _next_state(old, lam[k, i], w[k, i], lower[k, i],
                              upper[k, i])
            same = same and new == old
            state[k, i] = new
    return same


@njit(cache=True, inline="always")
def _next_state(old, multiplier, value, lower, upper):
    """The next guess of one row (+1 held at its upper limit, -1 at its
    lower, 0 free) from the guess ``old`` and its iterate's multiplier and
    value: a held row stays held while its multiplier has the right sign
    and is released otherwise, a free one is held at the limit it passes
    (`_next_guess`, `_next_box_guess`)."""
    if old > 0:
        return 1 if multiplier > 0.0 else 0
    if old < 0:
        return -1 if multiplier < 0.0 else 0
    return 1 if value > upper else (-1 if value < lower else 0)


@njit(cache=True)
def _stage_change_of_variables(C, rows, count, scratch, out):
    """Writes into ``out`` M^-1 for the inputs w = M u of one stage whose
    first ``count`` entries are the held rows C[rows[:count]] u and whose
    others complete them to a basis (orthonormal, orthogonal to the held
    rows): the free entries then move the inputs along the held rows' null
    space only. ``scratch``: (M, basis, work (nu, nu), r (1, nu)), no
    allocation per stage."""
    nu = C.shape[1]
    M, basis, work, r = scratch[0], scratch[1], scratch[2], scratch[3][0]
    filled = 0
    for j in range(count):
        for a in range(nu):
            M[j, a] = C[rows[j], a]
            r[a] = M[j, a]
        for b in range(filled):
            dot = 0.0
            for a in range(nu):
                dot += basis[b, a] * M[j, a]
            for a in range(nu):
                r[a] -= dot * basis[b, a]
        norm = 0.0
        for a in range(nu):
            norm += r[a] * r[a]
        norm = np.sqrt(norm)
        for a in range(nu):
            basis[filled, a] = r[a] / norm
        filled += 1
    e = 0
    while filled < nu:
        for a in range(nu):
            r[a] = 1.0 if a == e else 0.0
        for b in range(filled):
            c = basis[b, e]
            for a in range(nu):
                r[a] -= c * basis[b, a]
        norm = 0.0
        for a in range(nu):
            norm += r[a] * r[a]
        norm = np.sqrt(norm)
        if norm > 1e-6:
            for a in range(nu):
                basis[filled, a] = r[a] / norm
                M[filled, a] = basis[filled, a]
            filled += 1
        e += 1
    _small_inverse(M, work, out)


@njit(cache=True)
def _small_inverse(M, work, out):
    """out = M^-1 by Gauss-Jordan elimination with partial pivoting (M
    square and small; ``work`` scratch of its shape); raises LinAlgError
    for a singular M."""
    n = M.shape[0]
    for i in range(n):
        for j in range(n):
            work[i, j] = M[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        pivot = c
        for i in range(c + 1, n):
            if abs(work[i, c]) > abs(work[pivot, c]):
                pivot = i
        if work[pivot, c] == 0.0:
            raise np.linalg.LinAlgError("singular change of variables")
        if pivot != c:
            for j in range(n):
                work[c, j], work[pivot, j] = work[pivot, j], work[c, j]
                out[c, j], out[pivot, j] = out[pivot, j], out[c, j]
        scale = 1.0 / work[c, c]
        for j in range(n):
            work[c, j] *= scale
            out[c, j] *= scale
        for i in range(n):
            if i == c:
                continue
            factor = work[i, c]
            if factor != 0.0:
                for j in range(n):
                    work[i, j] -= factor * work[c, j]
                    out[i, j] -= factor * out[c, j]


@njit(cache=True)
def _independent_rows(C, state, k, rows, basis, r):
    """Writes into ``rows`` the rows held at stage k (state != 0), skipping
    any that depends on those before it (Gram-Schmidt, in row order);
    clears the state of the skipped ones. Returns their count. ``basis``
    (nu, nu) and ``r`` (nu,): scratch."""
    nc, nu = C.shape
    count = 0
    for i in range(nc):
        if state[k, i] == 0:
            continue
        for a in range(nu):
            r[a] = C[i, a]
        for b in range(count):
            dot = 0.0
            for a in range(nu):
                dot += basis[b, a] * C[i, a]
            for a in range(nu):
                r[a] -= dot * basis[b, a]
        norm, size = 0.0, 0.0
        for a in range(nu):
            norm += r[a] * r[a]
            size += C[i, a] * C[i, a]
        norm = np.sqrt(norm)
        if count < nu and norm > 1e-9 * np.sqrt(size):
            for a in range(nu):
                basis[count, a] = r[a] / norm
            rows[count] = i
            count += 1
        else:
            state[k, i] = 0
    return count


@njit(cache=True)
def _row_state(C, du, mu, lower, upper, k, i):
    """The guess for row i of stage k from the inputs du and multipliers
    mu: +1 held at its upper limit, -1 at its lower one, 0 free."""
    value = 0.0
    for j in range(C.shape[1]):
        value += C[i, j] * du[k, j]
    if mu[k, i] + (value - upper[k, i]) > 0:
        return 1
    if mu[k, i] + (value - lower[k, i]) < 0:
        return -1
    return 0


@njit(cache=True)
def _change_inputs(k, T, Bd, Hxu, Huu, gu, Bt, Hxut, Huut, gut, HT):
    """Stage k in the inputs w with du = T w: B T, Hxu T, T^T Huu T,
    T^T gu into the t-arrays (loops: a BLAS call per small product costs
    more; ``HT`` (nu, nu) scratch)."""
    nx, nu = Bd.shape[1], Bd.shape[2]
    for i in range(nx):
        for j in range(nu):
            b, h = 0.0, 0.0
            for n in range(nu):
                b += Bd[k, i, n] * T[n, j]
                h += Hxu[k, i, n] * T[n, j]
            Bt[k, i, j], Hxut[k, i, j] = b, h
    for i in range(nu):
        for j in range(nu):
            total = 0.0
            for n in range(nu):
                total += Huu[k, i, n] * T[n, j]
            HT[i, j] = total
    for i in range(nu):
        g = 0.0
        for n in range(nu):
            g += T[n, i] * gu[k, n]
        gut[k, i] = g
        for j in range(nu):
            total = 0.0
            for n in range(nu):
                total += T[n, i] * HT[n, j]
            Huut[k, i, j] = total


#: Guesses of the polytope active set remembered to detect a cycle.
CYCLE_MEMORY = 4
#: Held-row patterns whose change of variables the polytope active set
#: keeps (the quadrotor's stages share a few: 25-30 -> 13 us for the 80
#: stages of a start-up QP).
PATTERN_MEMORY = 16


@njit(cache=True)
def _cached_change_of_variables(C, rows, count, scratch, keys, inverses,
                                out):
    """`_stage_change_of_variables` into ``out``, the same M^-1 taken
    from ``inverses`` when its pattern of held rows (a bit mask of the
    rows, which come in row order) is one of ``keys`` (-1: empty); a new
    pattern fills an empty slot (none left or more than 62 rows: not
    kept)."""
    nu = C.shape[1]
    key = 0
    if C.shape[0] <= 62:
        for j in range(count):
            key |= np.int64(1) << rows[j]
        for slot in range(keys.size):
            if keys[slot] == key:
                for a in range(nu):
                    for b in range(nu):
                        out[a, b] = inverses[slot, a, b]
                return
    _stage_change_of_variables(C, rows, count, scratch, out)
    if C.shape[0] <= 62:
        for slot in range(keys.size):
            if keys[slot] == -1:
                keys[slot] = key
                inverses[slot] = out
                return


@njit(cache=True)
def changed_inputs(T, Bd, Hxu, Huu):
    """(B T, Hxu T, T^T Huu T) of every stage: the matrices in the inputs
    w with du = T w (T square)."""
    N, nx, nu = Bd.shape
    Bt, Hxut, Huut = np.zeros_like(Bd), np.zeros_like(Hxu), np.zeros_like(
        Huu)
    HT = np.empty((nu, nu))
    for k in range(N):
        for i in range(nx):
            for n in range(nu):
                b, h = Bd[k, i, n], Hxu[k, i, n]
                for j in range(nu):
                    Bt[k, i, j] += b * T[n, j]
                    Hxut[k, i, j] += h * T[n, j]
        HT[:] = 0.0
        for i in range(nu):
            for n in range(nu):
                c = Huu[k, i, n]
                for j in range(nu):
                    HT[i, j] += c * T[n, j]
        for n in range(nu):
            for i in range(nu):
                c = T[n, i]
                for j in range(nu):
                    Huut[k, i, j] += c * HT[n, j]
    return Bt, Hxut, Huut


@njit(cache=True)
def polytope_active_set_solve(Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap,
                              defects, C, lower, upper, mu, max_iterations,
                              free_factor, have_free_factor):
    """`corrected_polytope_active_set_solve` from the multipliers alone
    (no correction of their guess): (dx, du, mu, iterations, converged,
    free_factor, have_free_factor)."""
    dx, du, mu, iterations, converged, free_factor, have_free_factor, _ = \
        corrected_polytope_active_set_solve(
            Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects, C, lower,
            upper, mu, max_iterations, free_factor, have_free_factor,
            np.zeros(mu.shape, dtype=np.int8))
    return dx, du, mu, iterations, converged, free_factor, have_free_factor


@njit(cache=True)
def corrected_polytope_active_set_solve(Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu,
                                        gap, defects, C, lower, upper, mu,
                                        max_iterations, free_factor,
                                        have_free_factor, correction):
    """Primal-dual active set on general input limits lower <= C du_k <=
    upper (C (nc, nu), any nc; lower, upper (N, nc), infinite for none),
    the counterpart of `active_set_solve` for limits that are no box in
    any variables (the quadrotor's rotor limits and torque box together).

    The first guess of the held rows comes from the multipliers mu
    (N, nc) (warm start), each next one from the iterate and the guess it
    solved (`_next_guess`); each iteration changes variables per stage to
    w = M_k du_k whose first entries are the held rows
    (`_stage_change_of_variables`), holds those at their limits and
    minimises over the rest by `riccati_solve`; the held entries'
    multipliers, read off the gradient, are the rows' multipliers. Held
    rows that depend on others of their stage are released. While no row
    binds no variables change and ``free_factor`` (the factor of the
    unconstrained problem) is reused. The guess of an iteration depends
    only on the guess before it, so a guess met again within the last
    ``CYCLE_MEMORY`` iterations means a cycle: it returns unconverged at
    once (the caller hands the QP on) instead of running to
    ``max_iterations``.

    ``correction`` (N, nc; the previous step's, in its own stages) moves
    the first guess as the previous step's iterations moved theirs: +1/-1
    holds a row at its upper/lower limit, 2 releases it, at the stage it
    names and a few before (`_corrected_state`: the plan is shifted by a
    stage and the held regions' ends move on by a stage or two a step).
    On the team's first 500 full-RTI steps: QPs taking 3 or more
    iterations 91 -> 49, 4 or more 32 -> 15 (hand-offs counted),
    iterations 836 -> 740 (the same fixed points: the KKT points).
    Returns (dx, du, mu, iterations, converged, free_factor,
    have_free_factor, this call's correction): +1/-1 for a row held at
    the end but not by the multipliers' first guess, 2 for one released,
    zeros unless converged."""
    N, nx, nu = Bd.shape
    nc = C.shape[0]
    new_correction = np.zeros((N, nc), dtype=np.int8)
    first = np.zeros((N, nc), dtype=np.int8)  # the multipliers' guess
    du = np.zeros((N, nu))
    state = np.zeros((N, nc), dtype=np.int8)  # +1 upper, -1 lower, 0 free
    previous = np.zeros(nc, dtype=np.int8)  # a stage's guess, kept
    seen = np.zeros((CYCLE_MEMORY, N, nc), dtype=np.int8)
    rows = np.zeros((N, nu), dtype=np.int64)
    counts = np.zeros(N, dtype=np.int64)
    Minv = np.zeros((N, nu, nu))
    Bt, Hxut, Huut = np.empty_like(Bd), np.empty_like(Hxu), \
        np.empty_like(Huu)
    gut = np.empty_like(gu)
    free = np.ones((N, nu), dtype=np.bool_)
    fixed = np.zeros((N, nu))
    dx = np.zeros((N + 1, nx))
    # Per-stage scratch: (M, basis, work, r), and T^T Huu's Huu T.
    scratch = (np.zeros((nu, nu)), np.zeros((nu, nu)), np.zeros((nu, nu)),
               np.zeros((1, nu)))
    HT = np.empty((nu, nu))
    # The factor of the held rows last solved (`factored_*`), refactored
    # from the last stage whose rows changed.
    # (Allocated at the first held row: most calls hold none.)
    factor = (np.empty((0, nx, nx)), np.empty((0, nu, nu)),
              np.empty((0, nu, nx)), np.empty((0, nu, nx)))
    have_factor = False
    feedforward, affine = np.empty((0, nu)), np.empty((0, nx))  # its sweep
    factored_rows = np.zeros((N, nu), dtype=np.int64)
    factored_counts = np.zeros(N, dtype=np.int64)
    # M^-1 of the held-row patterns met (they depend on C only).
    pattern_keys = np.full(PATTERN_MEMORY, -1, dtype=np.int64)
    pattern_inverses = np.empty((PATTERN_MEMORY, nu, nu))
    # The first guess from the multipliers (warm start) at du = 0; the
    # next ones from each iterate and the guess it solved (`_next_guess`).
    corrected = False  # (none after a step where no row bound)
    for k in range(N):
        for i in range(nc):
            corrected = corrected or correction[k, i] != 0
    for k in range(N):
        for i in range(nc):
            first[k, i] = _row_state(C, du, mu, lower, upper, k, i)
            state[k, i] = _corrected_state(first[k, i], correction, k, i) \
                if corrected else first[k, i]
        counts[k] = _independent_rows(C, state, k, rows[k], scratch[1],
                                      scratch[3][0])
    for iteration in range(1, max_iterations + 1):
        all_free = True
        for k in range(N):
            all_free = all_free and counts[k] == 0
        for back in range(min(iteration - 1, CYCLE_MEMORY)):
            if np.array_equal(seen[back], state):
                return (dx, du, mu, iteration - 1, False, free_factor,
                        have_free_factor, new_correction)
        seen[(iteration - 1) % CYCLE_MEMORY] = state
        if all_free:
            if not have_free_factor:
                free[:] = True
                free_factor = riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN,
                                             free)
                have_free_factor = True
            dx, du_new = _free_riccati_solve(Ad, Bd, free_factor, gx, gu,
                                             gap, defects)
            mu_new = np.zeros((N, nc))
        else:
            # Stages whose held rows are those of the last factor keep
            # their variables and, above the last changed one, their
            # factor (the recursion runs backwards).
            top = -1
            if not have_factor:
                factor = (np.empty((N + 1, nx, nx)), np.empty((N, nu, nu)),
                          np.empty((N, nu, nx)), np.empty((N, nu, nx)))
                factor[0][N] = HN
                feedforward = np.zeros((N, nu))
                affine = np.empty((N + 1, nx))
            for k in range(N):
                changed = not have_factor or counts[k] != factored_counts[k]
                for j in range(counts[k]):
                    changed = changed or rows[k, j] != factored_rows[k, j]
                if changed:
                    top = k
                    factored_counts[k] = counts[k]
                    factored_rows[k] = rows[k]
                if changed and counts[k] == 0:  # M = I: the stage as it is
                    for a in range(nu):
                        for b in range(nu):
                            Minv[k, a, b] = 1.0 if a == b else 0.0
                    Bt[k], Hxut[k], Huut[k], gut[k] = Bd[k], Hxu[k], \
                        Huu[k], gu[k]
                elif changed:
                    _cached_change_of_variables(C, rows[k], counts[k],
                                                scratch, pattern_keys,
                                                pattern_inverses, Minv[k])
                    _change_inputs(k, Minv[k], Bd, Hxu, Huu, gu, Bt, Hxut,
                                   Huut, gut, HT)
                for j in range(nu):
                    free[k, j] = j >= counts[k]
                    fixed[k, j] = 0.0
                    if j < counts[k]:
                        i = rows[k, j]
                        fixed[k, j] = upper[k, i] if state[k, i] > 0 \
                            else lower[k, i]
            riccati_refactor(Ad, Bt, Hxx, Hxut, Huut, free, factor, top)
            have_factor = True
            # The backward sweep above ``top`` is the last one's, too.
            dx, w, lam = _held_riccati_sweeps(Ad, Bt, Hxut, Huut, factor,
                                              free, fixed, gx, gut, gap,
                                              defects, True, feedforward,
                                              affine, top)
            du_new = np.empty((N, nu))
            mu_new = np.zeros((N, nc))
            for k in range(N):
                for i in range(nu):
                    total = 0.0
                    for j in range(nu):
                        total += Minv[k, i, j] * w[k, j]
                    du_new[k, i] = total
                for j in range(counts[k]):
                    mu_new[k, rows[k, j]] = lam[k, j]
        same = _next_guess(C, du_new, mu_new, lower, upper, state, rows,
                           counts, scratch, previous)
        du, mu = du_new, mu_new
        if same:
            for k in range(N):
                for i in range(nc):
                    if state[k, i] != 0 and first[k, i] == 0:
                        new_correction[k, i] = state[k, i]
                    elif state[k, i] == 0 and first[k, i] != 0:
                        new_correction[k, i] = 2
            return (dx, du, mu, iteration, True, free_factor,
                    have_free_factor, new_correction)
    return (dx, du, mu, max_iterations, False, free_factor, have_free_factor,
            new_correction)


#: Stages after a row's own (the plan shifted by one) over which the
#: previous step's correction holds it (1) and releases it (3): on the
#: team's first 500 full-RTI steps QPs with 4 or more iterations or a
#: hand-off 32 -> 15 (1 and 1: 26), the same with the default Jacobian
#: interval (25 -> 25).
CORRECTION_HOLDS = 1
CORRECTION_RELEASES = 3


@njit(cache=True, inline="always")
def _corrected_state(guess, correction, k, i):
    """Row i of stage k of the first guess ``guess`` moved by the previous
    step's ``correction``: released if that released it at stage k or up
    to `CORRECTION_RELEASES` stages later, else ``guess`` if held there,
    else held as the correction held it at stage k or up to
    `CORRECTION_HOLDS` stages later (the nearest first)."""
    N = correction.shape[0]
    for j in range(k, min(N, k + CORRECTION_RELEASES + 1)):
        if correction[j, i] == 2:
            return np.int8(0)
    if guess != 0:
        return guess
    for j in range(k, min(N, k + CORRECTION_HOLDS + 1)):
        if correction[j, i] != 0:
            return correction[j, i]
    return np.int8(0)


@njit(cache=True)
def _next_guess(C, du, mu, lower, upper, state, rows, counts, scratch,
                previous):
    """The next guess of `polytope_active_set_solve` in place of the
    guess ``state`` (its held rows into ``rows`` and ``counts``, dependent
    ones released) from the iterate (du, mu) of ``state``: a held row
    stays held while its multiplier has the right sign and is released
    otherwise; a free row is held at the limit it passes. Returns whether
    the guess is the one before with every row not held within its
    limits (1e-9 relative: a row released as dependent sits where the
    held ones put it): then the iterate is a KKT point. ``previous``
    (nc,): scratch.

    A held row never jumps to its opposite limit: the rule of the first
    guess (multiplier plus distance, `_row_state`) does when the
    multiplier exceeds the limits' width, as the rotor rows' (width 1)
    do at the thesis' overlapping start, where their guesses then swung
    between the two limits and cycled (team, first 500 full-RTI steps:
    143 QPs cycled or ran out of iterations; with this rule 2, the rest
    settled in 1-7 iterations, most in 2-3). Both rules have the same
    fixed points: the KKT points."""
    N, nc = state.shape
    nu = C.shape[1]
    same = True
    for k in range(N):
        held, moved = False, False
        for i in range(nc):
            previous[i] = state[k, i]
            value = 0.0
            for j in range(nu):
                value += C[i, j] * du[k, j]
            state[k, i] = _next_state(previous[i], mu[k, i], value,
                                      lower[k, i], upper[k, i])
            held = held or state[k, i] != 0
            moved = moved or state[k, i] != previous[i]
        if not held:
            counts[k] = 0
            for i in range(nc):
                same = same and previous[i] == 0
            continue
        # The rows of an unchanged guess are those it had (the test is
        # idempotent: ``previous`` is its output).
        if moved:
            counts[k] = _independent_rows(C, state, k, rows[k], scratch[1],
                                          scratch[3][0])
        for i in range(nc):
            if state[k, i] != previous[i]:
                same = False
            elif same and state[k, i] == 0:  # released: within its limits?
                value = 0.0
                for j in range(nu):
                    value += C[i, j] * du[k, j]
                if value > upper[k, i] + 1e-9 * (1.0 + abs(upper[k, i])) \
                        or value < lower[k, i] - 1e-9 * (
                            1.0 + abs(lower[k, i])):
                    same = False
    return same


@njit(cache=True)
def _rollout(Ad, Bd, gap, defects, du):
    """The states of the linearised dynamics from dx_0 = gap under du."""
    N, nx, nu = Bd.shape
    dx = np.empty((N + 1, nx))
    dx[0] = gap
    for k in range(N):
        for i in range(nx):
            total = defects[k, i]
            for j in range(nx):
                total += Ad[k, i, j] * dx[k, j]
            for j in range(nu):
                total += Bd[k, i, j] * du[k, j]
            dx[k + 1, i] = total
    return dx


@njit(cache=True)
def held_guess(held, lower, upper):
    """Multipliers (N, nc) from which `polytope_active_set_solve` (which
    starts from du = 0) guesses exactly the rows ``held`` (+1 upper, -1
    lower, 0 free): +-1e300 for the held ones, whatever the inputs; a
    value within the limits for the free ones (zero would hold a row whose
    limit the linearisation point's inputs pass: upper < 0 or lower > 0)."""
    N, nc = held.shape
    guess = np.empty((N, nc))
    for k in range(N):
        for i in range(nc):
            if held[k, i] != 0:
                guess[k, i] = 1e300 * held[k, i]
            elif np.isfinite(lower[k, i]) and np.isfinite(upper[k, i]):
                guess[k, i] = 0.5 * (lower[k, i] + upper[k, i])
            elif np.isfinite(upper[k, i]):
                guess[k, i] = min(0.0, upper[k, i])
            elif np.isfinite(lower[k, i]):
                guess[k, i] = max(0.0, lower[k, i])
            else:
                guess[k, i] = 0.0
    return guess


@njit(cache=True)
def _newton_gradient(C, lin_u, side, residual, slack, dual, target, out):
    """lin_u + sum over the finite sides j of the rows of g_j^T (D_j r_j +
    target_j / s_j) (g_j = +-C_i, D_j = z_j / s_j, r_j the limit's
    residual): the input gradient of the Newton step of
    `interior_point_solve` as a linear-quadratic problem."""
    N, nu = lin_u.shape
    nc = C.shape[0]
    for k in range(N):
        for j in range(nu):
            out[k, j] = lin_u[k, j]
        for i in range(nc):
            for e in range(2):
                if not side[k, i, e]:
                    continue
                s = slack[k, i, e]
                c = (dual[k, i, e] * residual[k, i, e] + target[k, i, e]) / s
                if e == 1:
                    c = -c
                for j in range(nu):
                    out[k, j] += c * C[i, j]


#: Fraction of the way to the boundary an interior point step goes at most.
TO_BOUNDARY = 0.995
#: The interior point's start, relative to the limits' and the gradients'
#: sizes (on the hand-offs of `team`: 6 iterations median, 8 at most;
#: 28 and 41 from unit multipliers, far below the solution's).
START = 0.1


@njit(cache=True)
def interior_point_solve(Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects, C,
                         lower, upper, max_iterations, tolerance,
                         polish_tolerance, polish_iterations):
    """Mehrotra predictor-corrector interior point on the linear-quadratic
    problem with input limits lower <= C du_k <= upper (lower, upper
    (N, nc), infinite for none), in Riccati form: each finite side j of a
    row (g_j du <= h_j with g = C_i, h = upper or g = -C_i, h = -lower)
    has a slack s_j and multiplier z_j; eliminating them leaves a
    linear-quadratic problem in the step with the input Hessians
    Huu_k + C^T D_k C, D_k = diag(z / s), so that each iteration is one
    `riccati_factor` and two `riccati_solve` (predictor and corrector).
    The step is solved for, not the new point: its rounding errors are
    relative to the step, which the slacks of held rows (near zero) need.
    The dynamics hold at every iterate (the start is a rollout), one step
    length for primal and dual (`TO_BOUNDARY`).

    The error is the largest of the limits' residual, the gradient of the
    Lagrangian in the inputs (through the dynamics, one adjoint sweep) and
    the largest s_j z_j, relative to the limits', the gradients' and both
    sizes. Below ``polish_tolerance`` the rows whose multiplier exceeds
    their slack (both relative) start `polytope_active_set_solve`
    (``polish_iterations``) whenever they changed: settled, its exact
    solution is returned. Near the solution the barrier's Hessian is so
    ill-conditioned that the residuals stop falling (on the hand-offs of
    `team`, near 1e-8) and then grow: the polish is what makes the
    solution exact. Otherwise, at an error below ``tolerance``, growing
    a thousandfold from its least, a Riccati step failing or
    ``max_iterations``, the iterate of the least error is returned. Returns (dx, du, multipliers (N, nc) signed as the active
    set's: z_upper - z_lower, iterations, converged, polished)."""
    N, nx, nu = Bd.shape
    nc = C.shape[0]
    side = np.zeros((N, nc, 2), dtype=np.bool_)  # (upper, lower) finite
    h = np.zeros((N, nc, 2))
    limit_scale = 1.0
    count = 0
    for k in range(N):
        for i in range(nc):
            for e in range(2):
                bound = upper[k, i] if e == 0 else -lower[k, i]
                if np.isfinite(bound):
                    side[k, i, e] = True
                    h[k, i, e] = bound
                    count += 1
                    limit_scale = max(limit_scale, abs(bound))
    count = max(count, 1)
    du = np.zeros((N, nu))
    dx = _rollout(Ad, Bd, gap, defects, du)
    lin_x, lin_u = _cost_gradients(Hxx, Hxu, Huu, HN, gx, gu, dx, du)
    gradient_scale = max(1.0, np.max(np.abs(lin_x)), np.max(np.abs(lin_u)))
    # Start: the slacks the limits' distances from du = 0 (at least
    # `START` of their size), the multipliers `START` of the gradients.
    s = np.ones((N, nc, 2))
    z = np.ones((N, nc, 2))
    for k in range(N):
        for i in range(nc):
            for e in range(2):
                if side[k, i, e]:
                    s[k, i, e] = max(h[k, i, e], START * (1.0 + abs(
                        h[k, i, e])))
                    z[k, i, e] = START * gradient_scale
                else:
                    z[k, i, e] = 0.0
    residual = np.zeros((N, nc, 2))  # g du + s - h
    ds, dz = np.zeros((N, nc, 2)), np.zeros((N, nc, 2))
    target = np.zeros((N, nc, 2))
    multipliers = np.zeros((N, nc))
    Hb = np.empty_like(Huu)
    gb = np.empty_like(gu)
    free = np.ones((N, nu), dtype=np.bool_)
    fixed = np.zeros((N, nu))
    no_gap, no_defects = np.zeros(nx), np.zeros((N, nx))
    # The rows of the last polish (2: none yet).
    held = np.full((N, nc), 2, dtype=np.int8)
    free_factor = (np.zeros((N + 1, nx, nx)), np.zeros((N, nu, nu)),
                   np.zeros((N, nu, nx)), np.zeros((N, nu, nx)))
    best = np.inf  # the smallest error met, and its iterate
    best_dx, best_du = dx.copy(), du.copy()
    best_multipliers = np.zeros((N, nc))
    iteration = 0
    for iteration in range(max_iterations + 1):
        mu = 0.0
        primal = 0.0
        worst = 0.0  # the largest s_j z_j
        largest = 1.0  # the largest multiplier
        for k in range(N):
            for i in range(nc):
                value = 0.0
                for j in range(nu):
                    value += C[i, j] * du[k, j]
                for e in range(2):
                    if side[k, i, e]:
                        r = (value if e == 0 else -value) + s[k, i, e] - \
                            h[k, i, e]
                        residual[k, i, e] = r
                        primal = max(primal, abs(r))
                        mu += s[k, i, e] * z[k, i, e]
                        worst = max(worst, s[k, i, e] * z[k, i, e])
                        largest = max(largest, z[k, i, e])
                multipliers[k, i] = z[k, i, 0] - z[k, i, 1]
        mu /= count
        lin_x, lin_u = _cost_gradients(Hxx, Hxu, Huu, HN, gx, gu, dx, du)
        reduced = adjoint_sweep(Ad, Bd, lin_x, lin_u)
        dual, dual_scale = 0.0, 1.0
        for k in range(N):
            for j in range(nu):
                total = 0.0
                for i in range(nc):
                    total += C[i, j] * multipliers[k, i]
                dual_scale = max(dual_scale, abs(total), abs(reduced[k, j]))
                dual = max(dual, abs(reduced[k, j] + total))
        error = max(primal / limit_scale, dual / dual_scale,
                    worst / (limit_scale * largest))
        if error <= polish_tolerance:
            # Held: a multiplier larger than its slack, both relative.
            changed = False
            for k in range(N):
                for i in range(nc):
                    state = 0
                    if side[k, i, 0] and z[k, i, 0] * limit_scale > s[
                            k, i, 0] * largest:
                        state = 1
                    elif side[k, i, 1] and z[k, i, 1] * limit_scale > s[
                            k, i, 1] * largest:
                        state = -1
                    changed = changed or state != held[k, i]
                    held[k, i] = state
            settled = False
            if changed:
                try:
                    pdx, pdu, pmu, _, settled, _, _ = \
                        polytope_active_set_solve(
                            Ad, Bd, Hxx, Hxu, Huu, HN, gx, gu, gap, defects,
                            C, lower, upper, held_guess(held, lower, upper),
                            polish_iterations, free_factor, False)
                except Exception:  # a singular Riccati step
                    settled = False
                if settled:
                    return pdx, pdu, pmu, iteration, True, True
        if error < best:  # kept: the residuals grow again near the end
            best = error
            best_dx[:], best_du[:] = dx, du
            best_multipliers[:] = multipliers
        if error <= tolerance or error > 1e3 * best:
            break
        if iteration == max_iterations:
            break
        for k in range(N):  # Huu + C^T D C
            for a in range(nu):
                for b in range(nu):
                    Hb[k, a, b] = Huu[k, a, b]
            for i in range(nc):
                d = z[k, i, 0] / s[k, i, 0] + z[k, i, 1] / s[k, i, 1]
                for a in range(nu):
                    ca = d * C[i, a]
                    for b in range(nu):
                        Hb[k, a, b] += ca * C[i, b]
        try:
            factor = riccati_factor(Ad, Bd, Hxx, Hxu, Hb, HN, free)
        except Exception:  # the barrier's Hessian lost its definiteness
            break
        # Predictor (affine scaling: target 0), then the corrector with
        # the centring target sigma mu - ds_aff dz_aff.
        target[:] = 0.0
        for phase in range(2):
            _newton_gradient(C, lin_u, side, residual, s, z, target, gb)
            ddx, ddu = riccati_solve(Ad, Bd, Hxu, Hb, factor, free, fixed,
                                     lin_x, gb, no_gap, no_defects)
            alpha = 1.0
            for k in range(N):
                for i in range(nc):
                    value = 0.0
                    for j in range(nu):
                        value += C[i, j] * ddu[k, j]
                    for e in range(2):
                        if not side[k, i, e]:
                            continue
                        # ds = -r - g ddu; S dz + Z ds = target - s z.
                        step = -residual[k, i, e] - (
                            value if e == 0 else -value)
                        ds[k, i, e] = step
                        dz[k, i, e] = (target[k, i, e] - s[k, i, e] * z[
                            k, i, e] - z[k, i, e] * step) / s[k, i, e]
                        if step < 0.0:
                            alpha = min(alpha, -s[k, i, e] / step)
                        if dz[k, i, e] < 0.0:
                            alpha = min(alpha, -z[k, i, e] / dz[k, i, e])
            if phase == 1:
                break
            mu_affine = 0.0
            for k in range(N):
                for i in range(nc):
                    for e in range(2):
                        mu_affine += (s[k, i, e] + alpha * ds[k, i, e]) * (
                            z[k, i, e] + alpha * dz[k, i, e])
            sigma = min(1.0, (mu_affine / count / mu) ** 3) if mu > 0.0 \
                else 0.0
            for k in range(N):
                for i in range(nc):
                    for e in range(2):
                        target[k, i, e] = sigma * mu - ds[k, i, e] * dz[
                            k, i, e] if side[k, i, e] else 0.0
        alpha = min(1.0, TO_BOUNDARY * alpha)
        for k in range(N):
            for j in range(nu):
                du[k, j] += alpha * ddu[k, j]
            for i in range(nc):
                for e in range(2):
                    if side[k, i, e]:
                        s[k, i, e] += alpha * ds[k, i, e]
                        z[k, i, e] += alpha * dz[k, i, e]
        for k in range(N + 1):
            for j in range(nx):
                dx[k, j] += alpha * ddx[k, j]
    return (best_dx, best_du, best_multipliers, iteration, best <= tolerance,
            False)


_LOADED = False


def load():
    """Calls every kernel that the backends call from Python once on a tiny
    problem: compiling (or loading from numba's cache) takes milliseconds
    per kernel at its first call, which would otherwise land in some MPC
    step of a run. Kernels that only other kernels call (`riccati_factor`,
    `riccati_solve`, `polytope_active_set_solve`) are compiled into their
    callers' code and not loaded on their own: each loaded kernel keeps its
    machine code in memory (`polytope_active_set_solve` about 10 MB, a
    copy of `corrected_polytope_active_set_solve`'s), and nothing in a run
    calls them from Python; nor `adjoint_sweep` (the NLPs' single
    shooting, which does not call `load`)."""
    global _LOADED
    if _LOADED:
        return
    Ad, Bd = np.eye(2)[None].copy(), np.ones((1, 2, 1))
    Hxx, Hxu, Huu = np.eye(2)[None].copy(), np.zeros((1, 2, 1)), \
        np.ones((1, 1, 1))
    gap, defects, du = np.zeros(2), np.zeros((1, 2)), np.zeros((1, 1))
    free = np.ones((1, 1), dtype=np.bool_)
    # The types of `riccati_factor`'s factor, never read with have_factor
    # False (as `RiccatiBackend._no_factor` gives them).
    factor = (np.zeros((2, 2, 2)), np.zeros((1, 1, 1)), np.zeros((1, 1, 2)),
              np.zeros((1, 1, 2)))
    changed_inputs(np.eye(1), Bd, Hxu, Huu)
    active_set_solve(Ad, Bd, Hxx, Hxu, Huu, np.eye(2), np.zeros((2, 2)),
                     du, gap, defects, du - 1.0, du + 1.0, du, 3, free,
                     factor, False)
    corrected_polytope_active_set_solve(
        Ad, Bd, Hxx, Hxu, Huu, np.eye(2), np.zeros((2, 2)), du, gap,
        defects, np.array([[1.0], [2.0]]), np.full((1, 2), -1.0),
        np.full((1, 2), np.inf), np.zeros((1, 2)), 3, factor, False,
        np.zeros((1, 2), dtype=np.int8))
    interior_point_solve(Ad, Bd, Hxx, Hxu, Huu, np.eye(2), np.zeros((2, 2)),
                         du, gap, defects, np.array([[1.0], [2.0]]),
                         np.full((1, 2), -1.0), np.full((1, 2), np.inf), 3,
                         1e-8, 1e-6, 3)
    # The step's own (a first call otherwise lands in a step of the run).
    z = np.zeros(5)
    plan = np.zeros(6)
    shifted_plan(plan, 1, 2, 1)
    plan.setflags(write=False)  # as a Context's discrete state gives it
    shifted_plan(plan, 1, 2, 1)
    shifted_rows(np.zeros((2, 3)))
    finite(np.zeros((2, 2)), du)
    held_guess(np.zeros((1, 2), dtype=np.int8), np.full((1, 2), -1.0),
               np.ones((1, 2)))
    stacked_solution(z, np.zeros((2, 2)), du, du)
    checked_plan(z, 1, 2, np.ones((1, 1)), np.zeros(1), np.ones(1),
                 np.zeros(1), np.ones(1))
    _LOADED = True
