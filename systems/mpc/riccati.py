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
`jacobian_interval` steps) and a step costs two O(N) sweeps. The whole
loop is one compiled call (`kernels.active_set_solve`).
"""

import numpy as np

from bearing_formation.systems.mpc.kernels import active_set_solve, load
from bearing_formation.systems.mpc.solvers import SolveResult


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
        # w = C u; identity (the quadrotor) needs no change of variables.
        self.C_inv = None if np.array_equal(C, np.eye(C.shape[0])) \
            else np.linalg.inv(C)
        self.max_iterations = max_iterations
        load()
        self._blocks = None  # scratch: the QP's matrices in stage blocks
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

    def solve(self, z_guess, y_guess, warm=None):
        """One QP. ``warm`` (a follower's `WarmStart`, or None for a cold
        solve) holds the previous multipliers and the last Riccati factor
        with the Jacobian generation it belongs to; both are replaced,
        never written into."""
        qp, model = self.qp, self.qp.model
        N, nx, nu = qp.N, model.nx, model.nu
        if qp.matrices_changed or self._blocks is None:
            self._prepare()
        gx = qp.q[:(N + 1) * nx].reshape(N + 1, nx)
        gu = qp.q[(N + 1) * nx:].reshape(N, nu)
        if self.C_inv is not None:  # d/dw = C^-T d/du per stage
            gu = gu @ self.C_inv
        saved = {} if warm is None else warm.solver
        multipliers = saved.get("multipliers")
        # Warm start: the previous multipliers shifted by one stage.
        lam = np.zeros((N, nu)) if multipliers is None else \
            np.concatenate([multipliers[1:], multipliers[-1:]])
        cached = saved.get("factor")
        if cached is not None and saved.get("generation") != (
                None if warm is None else warm.generation):
            cached = None  # the factor of older Jacobians
        have_factor = cached is not None
        if cached is None:  # typed placeholders; have_factor=False
            cached = (np.ones((N, nu), dtype=bool), (
                np.zeros((N + 1, nx, nx)), np.zeros((N, nu, nu)),
                np.zeros((N, nu, nx)), np.zeros((N, nu, nx))))
        try:
            # (Views of the QP's contiguous vectors: no copies.)
            dX, w, lam, iterations, success, free, factor = active_set_solve(
                *self._blocks, gx, np.ascontiguousarray(gu), qp.lower[:nx],
                qp.lower[nx:(N + 1) * nx].reshape(N, nx),
                qp.lower[(N + 1) * nx:].reshape(N, nu),
                qp.upper[(N + 1) * nx:].reshape(N, nu), lam,
                self.max_iterations, cached[0], cached[1], have_factor)
        except np.linalg.LinAlgError:  # a singular Quu: no solution here
            saved.clear()
            return SolveResult(z=z_guess, y=None, success=False,
                               iterations=0, status="singular Riccati step")
        if warm is not None:
            warm.solver = {"factor": (free, factor), "multipliers": lam,
                           "generation": warm.generation}
        self.path["free" if free.all() else "active"] += 1
        du = w if self.C_inv is None else w @ self.C_inv.T
        dz = np.concatenate([dX.ravel(), du.ravel()])
        success = success and bool(np.all(np.isfinite(dz)))
        return SolveResult(z=qp.z_bar + dz, y=None, success=success,
                           iterations=int(iterations),
                           status="solved" if success else
                           "active set did not settle")
