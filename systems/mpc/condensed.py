"""Exact QP backend for the follower MPCs: a Riccati solve while no input
limit binds, a condensed primal-dual active-set method when one does.

For a model whose input-constraint matrix C is square and invertible (the
quadrotor: C = I on (tau, T); the unicycle: C maps (v, w) to wheel speeds)
the deviation QP of `MultipleShootingQp` is

    min 1/2 dz^T H dz + q^T dz   s.t.  dynamics, gap,  l <= C du_k <= u.

ADMM (OSQP) needs tens to hundreds of iterations here: the inputs act on
the bearing only through h = 1 ms steps while the weights span six orders
of magnitude. The QP is solved exactly instead, in two ways:

* Unconstrained (the usual case: a formation in motion keeps its inputs
  inside their limits): the Riccati recursion of the linear-quadratic
  problem, factorised in O(N) when the QP's matrices change (every
  `jacobian_interval` steps) and solved in two O(N) sweeps per step. If the
  solution respects every limit it is the QP's solution.
* Otherwise, the states are eliminated, dX = Gamma dU + m, and with
  w = C u the limits become a box:

      min 1/2 w^T Hc w + fc^T w   s.t.  lw <= w <= uw,

  solved by a primal-dual active-set method warm-started from the previous
  multipliers. Hc is formed (O(N^2), `kernels.condensed_hessian`) only
  the first time a limit binds after a change of the matrices.

The horizon sweeps are compiled (`systems.mpc.kernels`).
"""

import numpy as np
import scipy.linalg.lapack

from systems.mpc.kernels import (
    adjoint_sweep,
    condensed_hessian,
    cost_to_go_sweep,
    forward_sweep,
    input_sensitivities,
    riccati_factor,
    riccati_solve,
)
from systems.mpc.solvers import SolveResult


class CondensedBackend:
    """Exact solver of the (deviation) QP of a `MultipleShootingQp`.

    ``path`` counts the solves by way: "riccati" (no limit binding) and
    "active_set"."""

    def __init__(self, qp, max_iterations=30):
        self.qp = qp
        C = np.asarray(qp.model.input_matrix, dtype=float)
        if C.shape[0] != C.shape[1] or abs(np.linalg.det(C)) < 1e-12:
            raise ValueError("the condensed backend needs a square, "
                             "invertible input constraint matrix; got "
                             f"shape {C.shape}")
        self.C = C
        # w = C u; identity (the quadrotor) needs no change of variables.
        self.C_inv = None if np.array_equal(C, np.eye(C.shape[0])) \
            else np.linalg.inv(C)
        self.max_iterations = max_iterations
        self._blocks = None
        self._riccati = None
        self._H = None  # condensed Hessian in w, formed when needed
        self._multipliers = None
        self._factor = None  # (free mask, Cholesky of H_FF)
        self.path = {"riccati": 0, "active_set": 0}

    # ---- when the QP's matrices change --------------------------------
    def _prepare(self):
        """Stage blocks of the new matrices and their Riccati factor."""
        qp, model = self.qp, self.qp.model
        nx = model.nx
        Ad, Bd, J, WJ, JN, WJN = qp._jacobians
        H = J.transpose(0, 2, 1) @ WJ
        self._blocks = (np.ascontiguousarray(Ad), np.ascontiguousarray(Bd),
                        np.ascontiguousarray(H[:, :nx, :nx]),
                        np.ascontiguousarray(H[:, :nx, nx:]),
                        np.ascontiguousarray(H[:, nx:, nx:]), JN.T @ WJN)
        try:
            self._riccati = riccati_factor(*self._blocks)
        except np.linalg.LinAlgError:  # singular Quu: active set only
            self._riccati = None
        self._H = None
        self._factor = None

    def _condense(self):
        """Hc in w: Gamma[k] = d dX_k / d dU (stage k depends on inputs
        0..k-1); the backward sweep S_k = Hxx_k + A_k^T S_{k+1} A_k gives
        Hc_kk = B_k^T S_{k+1} B_k + Huu_k and, for j < k, Hc_jk =
        Gamma_kj^T Y_k with Y_k = A_k^T S_{k+1} B_k + Hxu_k."""
        N, nu = self.qp.N, self.qp.model.nu
        Ad, Bd = self._blocks[:2]
        Y, D = cost_to_go_sweep(*self._blocks)
        Hc = condensed_hessian(input_sensitivities(Ad, Bd), Y, D)
        if self.C_inv is not None:  # Hw_jk = C^-T Hc_jk C^-1
            right = Hc.reshape(N, nu, N, nu) @ self.C_inv  # [j, a, k, l]
            Hc = (right.transpose(0, 2, 3, 1) @ self.C_inv).transpose(
                0, 3, 1, 2).reshape(N * nu, N * nu)
        self._H = Hc  # symmetric by construction
        self._factor = None

    # ---- every step ----------------------------------------------------
    def _data(self):
        """(gap, defects, gx, gu) of the current QP."""
        qp, nx, nu, N = self.qp, self.qp.model.nx, self.qp.model.nu, self.qp.N
        return (qp.lower[:nx], qp.lower[nx:(N + 1) * nx].reshape(N, nx),
                qp.q[:(N + 1) * nx].reshape(N + 1, nx),
                qp.q[(N + 1) * nx:].reshape(N, nu))

    def _to_w(self, du):
        return du if self.C_inv is None else du @ self.C.T

    def _from_w(self, w):
        return w if self.C_inv is None else w @ self.C_inv.T

    def _gradient(self, gap, defects, gx, gu):
        """Condensed gradient in w: the free response m (dX at dU = 0, one
        forward sweep), then one adjoint sweep."""
        Ad, Bd, Hxx, Hxu, _, HN = self._blocks
        N = self.qp.N
        m = forward_sweep(Ad, Bd, gap, defects, np.zeros(gu.shape))
        lin_x = np.empty_like(gx)
        lin_x[:N] = (Hxx @ m[:N, :, None])[:, :, 0] + gx[:N]
        lin_x[N] = HN @ m[N] + gx[N]
        lin_u = (m[:N, None, :] @ Hxu)[:, 0, :] + gu
        f = adjoint_sweep(Ad, Bd, lin_x, lin_u)
        if self.C_inv is not None:  # d/dw = C^-T d/du per stage
            f = f @ self.C_inv
        return f.ravel()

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

    def _active_set(self, f, lower, upper):
        """(w, success, iterations) of the box QP in w."""
        n = f.size
        nu = self.qp.model.nu
        # Warm start: the previous multipliers shifted by one stage.
        lam = np.zeros(n) if self._multipliers is None else np.concatenate(
            [self._multipliers[nu:], self._multipliers[-nu:]])
        w = np.clip(np.zeros(n), lower, upper)
        H = self._H
        success = False
        for iteration in range(1, self.max_iterations + 1):
            at_upper = lam + (w - upper) > 0
            at_lower = lam + (w - lower) < 0
            free = ~(at_upper | at_lower)
            w_new = np.where(at_upper, upper, np.where(at_lower, lower, 0.0))
            if free.any():
                w_new[free] = self._solve_free(free, f, w_new)
            lam_new = -(H @ w_new + f)
            lam_new[free] = 0.0
            same = np.array_equal(at_upper, lam_new + (w_new - upper) > 0) \
                and np.array_equal(at_lower, lam_new + (w_new - lower) < 0)
            w, lam = w_new, lam_new
            if same:
                success = True
                break
        self._multipliers = lam
        return w, success, iteration

    def solve(self, z_guess, y_guess):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        if qp.matrices_changed or self._blocks is None:
            self._prepare()
        gap, defects, gx, gu = self._data()
        lower = qp.lower[(N + 1) * nx:].reshape(N, nu)
        upper = qp.upper[(N + 1) * nx:].reshape(N, nu)
        solved = False
        if self._riccati is not None:
            Ad, Bd = self._blocks[:2]
            dX, du = riccati_solve(Ad, Bd, *self._riccati, gx, gu, gap,
                                   defects)
            w = self._to_w(du)
            solved = bool(np.all(w >= lower) and np.all(w <= upper))
            iterations = 1
        if solved:
            self.path["riccati"] += 1
            self._multipliers = None
            success = True
        else:  # a limit binds: the condensed active-set method
            self.path["active_set"] += 1
            if self._H is None:
                self._condense()
            w, success, iterations = self._active_set(
                self._gradient(gap, defects, gx, gu), lower.ravel(),
                upper.ravel())
            du = self._from_w(w.reshape(N, nu))
            dX = forward_sweep(*self._blocks[:2], gap, defects, du)
        dz = np.concatenate([dX.ravel(), du.ravel()])
        success = success and bool(np.all(np.isfinite(dz)))
        return SolveResult(z=qp.z_bar + dz, y=None, success=success,
                           iterations=iterations,
                           status="solved" if success else
                           "active set did not settle")
