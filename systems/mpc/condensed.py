"""Condensed backend: eliminate the states, solve a dense box-constrained QP
in the inputs by a primal-dual active-set method.

For a small model with a square, invertible input-constraint matrix C
(the unicycle: C maps (v, w) to wheel speeds) the deviation QP of
`MultipleShootingQp`

    min 1/2 dz^T H dz + q^T dz   s.t.  dynamics, gap,  l <= C du_k <= u

becomes, with dX = Gamma dU + m (the states as affine functions of the
inputs) and w = C u (so that the limits are a box),

    min 1/2 w^T Hc w + fc^T w   s.t.  lw <= w <= uw.

ADMM (OSQP) needs hundreds of iterations on this problem: the inputs act
on the bearing only through h = 1 ms steps while the weights span six
orders of magnitude. The condensed problem is solved exactly instead. Hc
and the transition matrices only change when the QP's matrices change
(every `jacobian_interval` steps); in between a step costs a few
matrix-vector products and, while the active set holds, one cached
Cholesky solve.
"""

import numpy as np
import scipy.linalg

from systems.mpc.solvers import SolveResult


class CondensedBackend:
    """Exact solver of the (deviation) QP of a `MultipleShootingQp`."""

    def __init__(self, qp, max_iterations=30):
        self.qp = qp
        C = np.asarray(qp.model.input_matrix, dtype=float)
        if C.shape[0] != C.shape[1] or abs(np.linalg.det(C)) < 1e-12:
            raise ValueError("the condensed backend needs a square, "
                             "invertible input constraint matrix")
        self.C_inv = np.linalg.inv(C)
        self.max_iterations = max_iterations
        self._condensed = False
        self._w = None
        self._multipliers = None
        self._factor = None  # (free mask, Cholesky of H_FF)

    def _condense(self):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        Ad, Bd, J, WJ, JN, WJN = qp._jacobians
        H = np.einsum("kri,krj->kij", J, WJ)
        self._Hxx, self._Hxu = H[:, :nx, :nx], H[:, :nx, nx:]
        self._Huu = H[:, nx:, nx:]
        self._HN = JN.T @ WJN
        # dX_k = Gamma_k dU + T_k [gap; d]: k = 0..N.
        Gamma = np.zeros((N + 1, nx, N * nu))
        T = np.zeros((N + 1, nx, (N + 1) * nx))
        T[0, :, :nx] = np.eye(nx)
        for k in range(N):
            Gamma[k + 1] = Ad[k] @ Gamma[k]
            Gamma[k + 1][:, k * nu:(k + 1) * nu] += Bd[k]
            T[k + 1] = Ad[k] @ T[k]
            T[k + 1][:, (k + 1) * nx:(k + 2) * nx] += np.eye(nx)
        self._Gamma, self._T = Gamma, T
        # Qx Gamma for the stages and the terminal state.
        QG = np.concatenate([self._Hxx @ Gamma[:N], (self._HN @ Gamma[N])[None]])
        G2 = Gamma.reshape((N + 1) * nx, N * nu)
        Hc = G2.T @ QG.reshape((N + 1) * nx, N * nu)
        # Cross terms: sum_k Gamma_k^T Hxu_k E_k with E_k selecting du_k.
        cross = np.einsum("kia,kib->kab", Gamma[:N], self._Hxu)  # (N, NU, nu)
        S = np.zeros((N * nu, N * nu))
        for k in range(N):
            S[:, k * nu:(k + 1) * nu] += cross[k]
        Hc += S + S.T
        blocks = Hc.reshape(N, nu, N, nu)
        blocks[np.arange(N), :, np.arange(N), :] += self._Huu
        # Change of variables w = C u per stage.
        Cinv = np.kron(np.eye(N), self.C_inv)
        self._Cinv = Cinv
        Hw = Cinv.T @ Hc @ Cinv
        self._H = 0.5 * (Hw + Hw.T)
        self._factor = None
        self._condensed = True

    def _gradient(self):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        gap = qp.lower[:nx]
        defects = qp.lower[nx:(N + 1) * nx]
        m = self._T.reshape((N + 1) * nx, -1) @ np.concatenate([gap, defects])
        m = m.reshape(N + 1, nx)
        gx = qp.q[:(N + 1) * nx].reshape(N + 1, nx)
        gu = qp.q[(N + 1) * nx:].reshape(N, nu)
        # d cost / d dX_k at dU = 0, and the cross term Hxu^T m.
        lin_x = np.concatenate([
            np.einsum("kij,kj->ki", self._Hxx, m[:N]) + gx[:N],
            (self._HN @ m[N] + gx[N])[None]])
        lin_u = np.einsum("kij,ki->kj", self._Hxu, m[:N]) + gu
        f = self._Gamma.reshape((N + 1) * nx, N * nu).T @ lin_x.ravel() \
            + lin_u.ravel()
        return self._Cinv.T @ f, m

    def _solve_free(self, free, f, w):
        H = self._H
        if self._factor is None or not np.array_equal(self._factor[0], free):
            self._factor = (free.copy(), scipy.linalg.cho_factor(
                H[np.ix_(free, free)], check_finite=False))
        rhs = -(f[free] + H[np.ix_(free, ~free)] @ w[~free])
        return scipy.linalg.cho_solve(self._factor[1], rhs,
                                      check_finite=False)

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
            if np.any(free):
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
        du = self._Cinv @ w
        dX = (self._Gamma.reshape((N + 1) * nx, n) @ du).reshape(N + 1, nx) + m
        dz = np.concatenate([dX.ravel(), du])
        success = success and bool(np.all(np.isfinite(dz)))
        return SolveResult(z=qp.z_bar + dz, y=None, success=success,
                           iterations=iteration,
                           status="solved" if success else
                           "active set did not settle")
