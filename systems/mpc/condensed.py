"""Condensed backend: eliminate the states, solve a dense box-constrained QP
in the inputs by a primal-dual active-set method.

For a model whose input-constraint matrix C is square and invertible (the
quadrotor: C = I on (tau, T); the unicycle: C maps (v, w) to wheel speeds)
the deviation QP of `MultipleShootingQp`

    min 1/2 dz^T H dz + q^T dz   s.t.  dynamics, gap,  l <= C du_k <= u

becomes, with dX = Gamma dU + m (the states as affine functions of the
inputs) and w = C u (so that the limits are a box),

    min 1/2 w^T Hc w + fc^T w   s.t.  lw <= w <= uw.

ADMM (OSQP) needs tens to hundreds of iterations here: the inputs act on
the bearing only through h = 1 ms steps while the weights span six orders
of magnitude. The condensed problem is solved exactly instead.

Cost. Hc, Gamma and the Cholesky factor only change when the QP's
matrices do (every `jacobian_interval` steps). Condensing is O(N^2) with
one backward Riccati-like sweep (S_k = Q_k + A_k^T S_{k+1} A_k) and one
batched product, never the dense Gamma^T Q Gamma. In between, a step is
one forward sweep for the free response m, two matrix-vector products with
Gamma and, while the active set holds (every step of a converged
formation: no input at its limit), one cached Cholesky solve.
"""

import numpy as np
import scipy.linalg.lapack

from systems.mpc.solvers import SolveResult


class CondensedBackend:
    """Exact solver of the (deviation) QP of a `MultipleShootingQp`."""

    def __init__(self, qp, max_iterations=30):
        self.qp = qp
        C = np.asarray(qp.model.input_matrix, dtype=float)
        if C.shape[0] != C.shape[1] or abs(np.linalg.det(C)) < 1e-12:
            raise ValueError("the condensed backend needs a square, "
                             "invertible input constraint matrix; got "
                             f"shape {C.shape}")
        # w = C u; identity (the quadrotor) needs no change of variables.
        self.C_inv = None if np.array_equal(C, np.eye(C.shape[0])) \
            else np.linalg.inv(C)
        self.max_iterations = max_iterations
        self._condensed = False
        self._multipliers = None
        self._factor = None  # (free mask, Cholesky of H_FF)

    def _condense(self):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        Ad, Bd, J, WJ, JN, WJN = qp._jacobians
        H = J.transpose(0, 2, 1) @ WJ
        Hxx, Hxu, Huu = H[:, :nx, :nx], H[:, :nx, nx:], H[:, nx:, nx:]
        HN = JN.T @ WJN
        # Gamma[k] = d dX_k / d dU; stage k depends on inputs 0..k-1 only.
        Gamma = np.zeros((N + 1, nx, N * nu))
        Gamma.reshape(N + 1, nx, N, nu)[np.arange(1, N + 1), :,
                                        np.arange(N), :] = Bd
        for k in range(1, N):
            np.matmul(Ad[k], Gamma[k, :, :k * nu],
                      out=Gamma[k + 1, :, :k * nu])
        # Backward sweep: S_k = Hxx_k + A_k^T S_{k+1} A_k (S_N = HN). Then
        # Hc_kk = B_k^T S_{k+1} B_k + Huu_k and, for j < k,
        # Hc_jk = Gamma_kj^T Y_k with Y_k = A_k^T S_{k+1} B_k + Hxu_k.
        AdT = Ad.transpose(0, 2, 1)
        S = np.empty((N + 1, nx, nx))
        S[N] = HN
        for k in range(N - 1, 0, -1):
            S[k] = Hxx[k] + AdT[k] @ S[k + 1] @ Ad[k]
        SB = S[1:] @ Bd
        Y = AdT @ SB + Hxu
        D = Bd.transpose(0, 2, 1) @ SB + Huu
        # Column block k of the strict upper triangle: Gamma_k^T Y_k.
        # (np.matmul: batched BLAS-like loops, 20x faster than einsum here.)
        upper = (Gamma[:N].transpose(0, 2, 1) @ Y).transpose(1, 0, 2) \
            .reshape(N * nu, N * nu)
        Hc = upper + upper.T
        blocks = Hc.reshape(N, nu, N, nu)
        blocks[np.arange(N), :, np.arange(N), :] += D
        if self.C_inv is not None:  # Hw_jk = C^-T Hc_jk C^-1
            right = blocks @ self.C_inv  # [j, a, k, l]
            Hc = (right.transpose(0, 2, 3, 1) @ self.C_inv).transpose(
                0, 3, 1, 2).reshape(N * nu, N * nu)
        self._Hxx, self._Hxu, self._HN = Hxx, Hxu, HN
        self._Ad = list(Ad)
        self._Gamma = Gamma.reshape((N + 1) * nx, N * nu)
        self._H = Hc  # symmetric by construction
        self._factor = None
        self._condensed = True

    def _from_w(self, w):
        if self.C_inv is None:
            return w
        n = self.C_inv.shape[0]
        return (w.reshape(-1, n) @ self.C_inv.T).ravel()

    def _gradient(self):
        """(fc, m): the condensed gradient and the free response m = dX at
        dU = 0 (from the initial gap and the dynamics defects)."""
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        defects = qp.lower[nx:(N + 1) * nx].reshape(N, nx)
        m = np.empty((N + 1, nx))
        m[0] = qp.lower[:nx]
        m[1:] = defects
        # m_{k+1} = A_k m_k + d_k, in place on row views (the one loop over
        # stages a step needs).
        rows = list(m)
        for A, previous, row in zip(self._Ad, rows, rows[1:]):
            row += A @ previous
        gx = qp.q[:(N + 1) * nx].reshape(N + 1, nx)
        gu = qp.q[(N + 1) * nx:].reshape(N, nu)
        lin_x = np.empty((N + 1, nx))
        lin_x[:N] = (self._Hxx @ m[:N, :, None])[:, :, 0] + gx[:N]
        lin_x[N] = self._HN @ m[N] + gx[N]
        lin_u = (m[:N, None, :] @ self._Hxu)[:, 0, :] + gu
        f = self._Gamma.T @ lin_x.ravel() + lin_u.ravel()
        if self.C_inv is not None:  # d/dw = C^-T d/du per stage
            f = (f.reshape(N, nu) @ self.C_inv).ravel()
        return f, m

    def _solve_free(self, free, f, w):
        """Minimiser over the free inputs with the others fixed at w."""
        H = self._H
        if self._factor is None or not np.array_equal(self._factor[0], free):
            H_FF = H if free.all() else H[np.ix_(free, free)]
            factor, info = scipy.linalg.lapack.dpotrf(H_FF, clean=False)
            if info != 0:
                raise ValueError("condensed Hessian is not positive definite "
                                 f"(LAPACK dpotrf info {info})")
            self._factor = (free.copy(), factor)
        rhs = -f[free]
        if not free.all():
            rhs = rhs - H[np.ix_(free, ~free)] @ w[~free]
        return scipy.linalg.lapack.dpotrs(self._factor[1], rhs)[0]

    def solve(self, z_guess, y_guess):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        if qp.matrices_changed or not self._condensed:
            self._condense()
        f, m = self._gradient()
        lower = qp.lower[(N + 1) * nx:]
        upper = qp.upper[(N + 1) * nx:]
        n = N * nu
        # Warm start: the previous multipliers shifted by one stage.
        lam = np.zeros(n) if self._multipliers is None else np.concatenate(
            [self._multipliers[nu:], self._multipliers[-nu:]])
        w = np.clip(np.zeros(n), lower, upper)
        c = 1.0
        success = False
        H = self._H
        for iteration in range(1, self.max_iterations + 1):
            at_upper = lam + c * (w - upper) > 0
            at_lower = lam + c * (w - lower) < 0
            free = ~(at_upper | at_lower)
            w_new = np.where(at_upper, upper, np.where(at_lower, lower, 0.0))
            if free.all():
                w_new = self._solve_free(free, f, w_new)
                lam_new = np.zeros(n)
            else:
                if free.any():
                    w_new[free] = self._solve_free(free, f, w_new)
                lam_new = -(H @ w_new + f)
                lam_new[free] = 0.0
            same = np.array_equal(at_upper, lam_new + c * (w_new - upper) > 0) \
                and np.array_equal(at_lower, lam_new + c * (w_new - lower) < 0)
            w, lam = w_new, lam_new
            if same:
                success = True
                break
        self._multipliers = lam
        du = self._from_w(w)
        dX = (self._Gamma @ du).reshape(N + 1, nx) + m
        dz = np.concatenate([dX.ravel(), du])
        success = success and bool(np.all(np.isfinite(dz)))
        return SolveResult(z=qp.z_bar + dz, y=None, success=success,
                           iterations=iteration,
                           status="solved" if success else
                           "active set did not settle")
