"""Exact QP backend of the follower MPCs: a primal-dual active-set method
whose every iteration is one Riccati solve.

For a model whose input-constraint matrix C is square and invertible (the
quadrotor: C = I on (tau, T); the unicycle: C maps (v, w) to wheel speeds)
the deviation QP of `MultipleShootingQp`,

    min 1/2 dz^T H dz + q^T dz   s.t.  dynamics, gap,  l <= C du_k <= u,

becomes, in w_k = C du_k, a linear-quadratic problem with box limits on
its inputs. ADMM (OSQP) needs tens to hundreds of iterations on it (the
inputs act on the bearing only through h = 1 ms steps, the weights span
six orders of magnitude); it is solved exactly instead.

Primal-dual active set (warm-started from the previous multipliers shifted
by one stage): guess which limits bind, hold those inputs at their limits,
minimise over the others, read the multipliers of the held ones off the
gradient (one adjoint sweep), and repeat until the guess reproduces itself.
The minimisation over the free inputs is the Riccati recursion with the
held inputs removed (`kernels.riccati_factor`): O(N) for any active set,
where eliminating the states gives a dense N nu x N nu Hessian, O(N^2) to
form and O(N^3) to factorise for every new active set. While no limit
binds (a formation in motion) the factor of the unconstrained problem is
reused from step to step until the QP's matrices change (every
`jacobian_interval` steps) and a step costs two O(N) sweeps.
"""

import numpy as np

from systems.mpc.kernels import (
    adjoint_sweep,
    load,
    riccati_factor,
    riccati_solve,
)
from systems.mpc.solvers import SolveResult


class RiccatiBackend:
    """Exact solver of the (deviation) QP of a `MultipleShootingQp`.

    ``path`` counts the solves by the number of limits binding: "free"
    (none) and "active" (some)."""

    def __init__(self, qp, max_iterations=30):
        self.qp = qp
        C = np.asarray(qp.model.input_matrix, dtype=float)
        if C.shape[0] != C.shape[1] or abs(np.linalg.det(C)) < 1e-12:
            raise ValueError("the riccati backend needs a square, "
                             "invertible input constraint matrix; got "
                             f"shape {C.shape}")
        self.C = C
        # w = C u; identity (the quadrotor) needs no change of variables.
        self.C_inv = None if np.array_equal(C, np.eye(C.shape[0])) \
            else np.linalg.inv(C)
        self.max_iterations = max_iterations
        load()
        self._blocks = None
        self._factor = None  # (free mask, Riccati factor)
        self._multipliers = None
        self.path = {"free": 0, "active": 0}

    def _prepare(self):
        """Stage blocks of the new matrices, in w = C u."""
        nx = self.qp.model.nx
        Ad, Bd, J, WJ, JN, WJN = self.qp._jacobians
        H = J.transpose(0, 2, 1) @ WJ
        Hxu, Huu = H[:, :nx, nx:], H[:, nx:, nx:]
        if self.C_inv is not None:
            Bd = Bd @ self.C_inv
            Hxu = Hxu @ self.C_inv
            Huu = self.C_inv.T @ Huu @ self.C_inv
        self._blocks = tuple(np.ascontiguousarray(b) for b in (
            Ad, Bd, H[:, :nx, :nx], Hxu, Huu, JN.T @ WJN))
        self._factor = None

    def _factored(self, free):
        """The Riccati factor for this active set (cached)."""
        if self._factor is None or not np.array_equal(self._factor[0], free):
            self._factor = (free.copy(), riccati_factor(*self._blocks, free))
        return self._factor[1]

    def solve(self, z_guess, y_guess):
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        if qp.matrices_changed or self._blocks is None:
            self._prepare()
        Ad, Bd, Hxx, Hxu, Huu, HN = self._blocks
        gap = qp.lower[:nx]
        defects = qp.lower[nx:(N + 1) * nx].reshape(N, nx)
        gx = qp.q[:(N + 1) * nx].reshape(N + 1, nx)
        gu = qp.q[(N + 1) * nx:].reshape(N, nu)
        if self.C_inv is not None:  # d/dw = C^-T d/du per stage
            gu = gu @ self.C_inv
        lower = qp.lower[(N + 1) * nx:].reshape(N, nu)
        upper = qp.upper[(N + 1) * nx:].reshape(N, nu)
        # Warm start: the previous multipliers shifted by one stage.
        lam = np.zeros((N, nu)) if self._multipliers is None else \
            np.concatenate([self._multipliers[1:], self._multipliers[-1:]])
        w = np.clip(np.zeros((N, nu)), lower, upper)
        success = False
        try:
            for iteration in range(1, self.max_iterations + 1):
                at_upper = lam + (w - upper) > 0
                at_lower = lam + (w - lower) < 0
                free = ~(at_upper | at_lower)
                fixed = np.where(at_upper, upper,
                                 np.where(at_lower, lower, 0.0))
                dX, w_new = riccati_solve(Ad, Bd, Hxu, Huu,
                                          self._factored(free), free, fixed,
                                          gx, gu, gap, defects)
                if free.all():
                    lam_new = np.zeros((N, nu))
                else:  # multipliers of the held inputs: minus the gradient
                    lin_x = np.empty_like(gx)
                    lin_x[:N] = (Hxx @ dX[:N, :, None])[:, :, 0] \
                        + (Hxu @ w_new[:, :, None])[:, :, 0] + gx[:N]
                    lin_x[N] = HN @ dX[N] + gx[N]
                    lin_u = (dX[:N, None, :] @ Hxu)[:, 0, :] \
                        + (Huu @ w_new[:, :, None])[:, :, 0] + gu
                    lam_new = -adjoint_sweep(Ad, Bd, lin_x, lin_u)
                    lam_new[free] = 0.0
                same = np.array_equal(
                    at_upper, lam_new + (w_new - upper) > 0) and \
                    np.array_equal(at_lower, lam_new + (w_new - lower) < 0)
                w, lam = w_new, lam_new
                if same:
                    success = True
                    break
        except np.linalg.LinAlgError:  # a singular Quu: no solution here
            return SolveResult(z=z_guess, y=None, success=False,
                               iterations=0, status="singular Riccati step")
        self._multipliers = lam
        self.path["free" if free.all() else "active"] += 1
        du = w if self.C_inv is None else w @ self.C_inv.T
        dz = np.concatenate([dX.ravel(), du.ravel()])
        success = success and bool(np.all(np.isfinite(dz)))
        return SolveResult(z=qp.z_bar + dz, y=None, success=success,
                           iterations=iteration,
                           status="solved" if success else
                           "active set did not settle")
