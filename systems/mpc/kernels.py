"""Compiled (numba) sweeps over the horizon for the condensed QP.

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


def stage_arrays(x, u, params):
    """(x, u, leader velocity (M, 3), distance (M,)) as contiguous float
    arrays, the parameters broadcast over the M stages."""
    M = x.shape[0]
    return (np.ascontiguousarray(x, dtype=float),
            np.ascontiguousarray(u, dtype=float),
            np.ascontiguousarray(np.broadcast_to(
                params["leader_velocity"], (M, 3)), dtype=float),
            np.ascontiguousarray(np.broadcast_to(
                params["distance"][:, 0], (M,)), dtype=float))


@njit(cache=True)
def forward_sweep(Ad, Bd, gap, defects, du):
    """States of the linearised dynamics: dx_0 = gap and
    dx_{k+1} = Ad_k dx_k + Bd_k du_k + d_k, for du (N, nu) -> (N+1, nx)."""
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
def input_sensitivities(Ad, Bd):
    """Gamma (N+1, nx, N nu): d dx_k / d du, zero for inputs j >= k."""
    N, nx, nu = Bd.shape
    gamma = np.zeros((N + 1, nx, N * nu))
    for k in range(N):
        columns = k * nu
        for i in range(nx):
            row = gamma[k + 1, i]
            for j in range(nx):
                a = Ad[k, i, j]
                if a != 0.0:
                    source = gamma[k, j]
                    for c in range(columns):  # contiguous: vectorised
                        row[c] += a * source[c]
            for j in range(nu):
                row[columns + j] = Bd[k, i, j]
    return gamma


@njit(cache=True)
def condensed_hessian(gamma, Y, D):
    """Hc (N nu, N nu) from Hc_jk = Gamma_kj^T Y_k (j < k), its transpose
    (j > k) and Hc_kk = D_k."""
    N, nx, nu = Y.shape
    H = np.empty((N * nu, N * nu))
    for k in range(N):
        for a in range(nu):
            for b in range(nu):
                H[k * nu + a, k * nu + b] = D[k, a, b]
        for c in range(k * nu):  # rows of the blocks j < k
            for b in range(nu):
                total = 0.0
                for i in range(nx):
                    total += gamma[k, i, c] * Y[k, i, b]
                H[c, k * nu + b] = total
                H[k * nu + b, c] = total
    return H


@njit(cache=True)
def _mm(A, B, transpose_a=False):
    """A B, or A^T B, in plain loops (numba's @ calls BLAS, whose call
    costs more than these small products)."""
    n = A.shape[1] if transpose_a else A.shape[0]
    inner = A.shape[0] if transpose_a else A.shape[1]
    m = B.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for k in range(inner):
            a = A[k, i] if transpose_a else A[i, k]
            if a != 0.0:
                for j in range(m):
                    out[i, j] += a * B[k, j]
    return out


@njit(cache=True)
def _mv(A, x, transpose_a=False):
    """A x, or A^T x, in plain loops."""
    n = A.shape[1] if transpose_a else A.shape[0]
    inner = A.shape[0] if transpose_a else A.shape[1]
    out = np.zeros(n)
    for i in range(n):
        total = 0.0
        for k in range(inner):
            total += (A[k, i] if transpose_a else A[i, k]) * x[k]
        out[i] = total
    return out


@njit(cache=True)
def cost_to_go_sweep(Ad, Bd, Hxx, Hxu, Huu, HN):
    """Backward sweep of the condensing: S_N = HN, S_k = Hxx_k +
    Ad_k^T S_{k+1} Ad_k; returns Y_k = Ad_k^T S_{k+1} Bd_k + Hxu_k
    (N, nx, nu) and D_k = Bd_k^T S_{k+1} Bd_k + Huu_k (N, nu, nu)."""
    N, nx, nu = Bd.shape
    Y = np.empty((N, nx, nu))
    D = np.empty((N, nu, nu))
    S = HN.copy()
    for k in range(N - 1, -1, -1):
        SB = _mm(S, Bd[k])
        Y[k] = Hxu[k] + _mm(Ad[k], SB, True)
        D[k] = Huu[k] + _mm(Bd[k], SB, True)
        if k > 0:
            S = Hxx[k] + _mm(Ad[k], _mm(S, Ad[k]), True)
    return Y, D


@njit(cache=True)
def riccati_factor(Ad, Bd, Hxx, Hxu, Huu, HN):
    """Riccati recursion of the unconstrained linear-quadratic problem
    min sum_k 1/2 [dx; du]^T H_k [dx; du] + ... s.t. the linearised
    dynamics: P_N = HN and, backwards,

        Quu = Huu_k + B^T P B,  Qux = Hxu_k^T + B^T P A,
        P_k = Hxx_k + A^T P A - Qux^T Quu^-1 Qux.

    Returns P (N+1, nx, nx), Quu^-1 (N, nu, nu), Qux (N, nu, nx) and the
    feedback K = -Quu^-1 Qux (N, nu, nx). O(N) where the condensed Hessian
    is O(N^2) to form and O(N^3) to factorise."""
    N, nx, nu = Bd.shape
    P = np.empty((N + 1, nx, nx))
    Quu_inv = np.empty((N, nu, nu))
    Qux = np.empty((N, nu, nx))
    K = np.empty((N, nu, nx))
    P[N] = HN
    for k in range(N - 1, -1, -1):
        A, B, S = Ad[k], Bd[k], P[k + 1]
        SA = _mm(S, A)
        SB = _mm(S, B)
        Quu = Huu[k] + _mm(B, SB, True)
        Qux[k] = Hxu[k].T + _mm(B, SA, True)
        Quu_inv[k] = np.linalg.inv(Quu)
        K[k] = -_mm(Quu_inv[k], Qux[k])
        Pk = Hxx[k] + _mm(A, SA, True) + _mm(Qux[k], K[k], True)
        P[k] = 0.5 * (Pk + Pk.T)
    return P, Quu_inv, Qux, K


@njit(cache=True)
def riccati_solve(Ad, Bd, P, Quu_inv, Qux, K, gx, gu, gap, defects):
    """The unconstrained minimiser for gradients gx (N+1, nx), gu (N, nu),
    dx_0 = gap and the defects: one backward sweep for the affine terms,
    one forward sweep. Returns (dx (N+1, nx), du (N, nu))."""
    N, nx, nu = Bd.shape
    feedforward = np.empty((N, nu))
    p = gx[N].copy()
    for k in range(N - 1, -1, -1):
        v = _mv(P[k + 1], defects[k]) + p
        qu = gu[k] + _mv(Bd[k], v, True)
        feedforward[k] = -_mv(Quu_inv[k], qu)
        p = gx[k] + _mv(Ad[k], v, True) + _mv(Qux[k], feedforward[k], True)
    dx = np.empty((N + 1, nx))
    du = np.empty((N, nu))
    dx[0] = gap
    for k in range(N):
        du[k] = _mv(K[k], dx[k]) + feedforward[k]
        dx[k + 1] = _mv(Ad[k], dx[k]) + _mv(Bd[k], du[k]) + defects[k]
    return dx, du
