"""Exact QP backend of the follower MPCs: a primal-dual active-set method
whose every iteration is one Riccati solve.

The deviation QP of `MultipleShootingQp`,

    min 1/2 dz^T H dz + q^T dz   s.t.  dynamics, gap,  l <= C du_k <= u,

is a linear-quadratic problem with limits on its inputs. For a model whose
input-constraint matrix C is square and invertible (the unicycle: C maps
(v, w) to wheel speeds) it becomes, in w_k = C du_k, one with box limits
(`kernels.active_set_solve`); a C with more rows than inputs (the
quadrotor: four rotor limits and the thesis' torque and thrust box) is no
box in any variables, and each iteration changes variables per stage so
that the rows held at their limits are inputs of their own
(`kernels.polytope_active_set_solve`). ADMM (OSQP) needs tens to
hundreds of iterations on it (the inputs act on the bearing only through
h = 1 ms steps, the weights span six orders of magnitude); it is solved
exactly instead. The primal-dual active set is not globally convergent:
for general limits a QP whose guess does not settle goes to a compiled
interior point in Riccati form (`kernels.interior_point_solve`), whose
held rows start the active set again, and only if that does not settle
to the backend's ``fallback`` (Clarabel, from `solvers.make_backend`).

Primal-dual active set (warm-started from the previous multipliers shifted
by one stage and, for general limits, the previous step's correction of
its first guess: `kernels.corrected_polytope_active_set_solve`): guess
which limits bind, hold those inputs at their limits,
minimise over the others, read the multipliers of the held ones off the
gradient (the costate of the solve's forward sweep), and repeat until the
guess reproduces itself (a held input whose multiplier has the wrong sign
released, a free one held at the limit it passes).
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

from bearing_formation.systems.mpc.kernels import (
    active_set_solve,
    changed_inputs,
    corrected_polytope_active_set_solve,
    finite,
    held_guess,
    interior_point_solve,
    load,
    shifted_rows,
    stacked_solution,
)
from bearing_formation.systems.mpc.result import SolveResult


class RiccatiBackend:
    """Exact solver of the (deviation) QP of a `MultipleShootingQp`.

    ``path`` counts the solves by the number of limits binding: "free"
    (none) and "active" (some), and those handed to an interior point
    method (see `_solve_by_interior_point`, `_box_by_interior_point`):
    "interior_point" (the compiled one) and, of those, "clarabel" (its
    solution not polished: the fallback's)."""

    def __init__(self, qp, max_iterations=30, fallback=None):
        self.qp = qp
        C = np.asarray(qp.model.input_matrix, dtype=float)
        nc, nu = C.shape
        if nc < nu or np.linalg.matrix_rank(C) < nu:
            raise ValueError("the riccati backend needs an input constraint "
                             "matrix of full column rank; got shape "
                             f"{C.shape} and rank {np.linalg.matrix_rank(C)}")
        # A square C: w = C u, box limits (identity needs no change).
        self.box = nc == nu
        self.C = np.ascontiguousarray(C)
        self.C_inv = None if not self.box or np.array_equal(
            C, np.eye(nu)) else np.linalg.inv(C)
        self._box_rows = np.eye(nu)  # the box's rows in w
        self.max_iterations = max_iterations
        load()
        self._blocks = None  # scratch: the QP's matrices in stage blocks
        self._views = None  # (q, lower, upper, their stage views)
        self._placeholder = None
        self._no_correction = None  # zeros: no correction of a first guess
        # For general limits: makes the backend that takes a QP whose
        # active set did not settle (`make_backend` gives Clarabel's).
        self._fallback = fallback
        self._fallback_backend = None  # built at its first use
        self.path = {"free": 0, "active": 0, "interior_point": 0,
                     "clarabel": 0}

    def _prepare(self):
        """Stage blocks of the new matrices, in w = C u."""
        jac = self.qp._jacobians
        Bd, Hxu, Huu = jac.Bd, jac.Hxu, jac.Huu
        if self.C_inv is not None:
            Bd, Hxu, Huu = changed_inputs(self.C_inv, Bd, Hxu, Huu)
        self._blocks = tuple(np.ascontiguousarray(b) for b in (
            jac.Ad, Bd, jac.Hxx, Hxu, Huu, jac.HN))

    def _no_factor(self):
        """A factor of the right types that the kernels never read (with
        have_factor False), made once."""
        if self._placeholder is None:
            N, nx, nu = self.qp.N, self.qp.model.nx, self.qp.model.nu
            self._placeholder = (
                np.zeros((N + 1, nx, nx)), np.zeros((N, nu, nu)),
                np.zeros((N, nu, nx)), np.zeros((N, nu, nx)))
        return self._placeholder

    def _warm_start(self, warm, width):
        """(the saved entries, the previous multipliers (N, width) shifted
        by one stage or zeros, the saved factor or None when it belongs to
        older Jacobians)."""
        saved = {} if warm is None else warm.solver
        multipliers = saved.get("multipliers")
        lam = np.zeros((self.qp.N, width)) if multipliers is None else \
            shifted_rows(multipliers)
        factor = saved.get("factor")
        if factor is not None and saved.get("generation") != (
                None if warm is None else warm.generation):
            factor = None  # the factor of older Jacobians
        return saved, lam, factor

    def solve(self, z_guess, y_guess, warm=None):
        """One QP. ``warm`` (a follower's `WarmStart`, or None for a cold
        solve) holds the previous multipliers and the last Riccati factor
        with the Jacobian generation it belongs to; both are replaced,
        never written into."""
        qp = self.qp
        N, nu = qp.N, qp.model.nu
        if qp.matrices_changed or self._blocks is None:
            self._prepare()
        if not self.box:
            return self._solve_polytope(z_guess, warm)
        gx, gu, gap, defects, lower, upper = self._stage_vectors()
        if self.C_inv is not None:  # d/dw = C^-T d/du per stage
            gu = gu @ self.C_inv
        saved, lam, cached = self._warm_start(warm, nu)
        have_factor = cached is not None
        if cached is None:  # typed placeholders; have_factor=False
            cached = (np.ones((N, nu), dtype=bool), self._no_factor())
        try:
            # (Views of the QP's contiguous vectors: no copies.)
            dX, w, lam, iterations, success, free, factor = active_set_solve(
                *self._blocks, gx, gu, gap, defects, lower, upper, lam,
                self.max_iterations, cached[0], cached[1], have_factor)
        except np.linalg.LinAlgError:  # a singular Quu: no solution here
            saved.clear()
            return SolveResult(z=z_guess, y=None, success=False,
                               iterations=0, status="singular Riccati step")
        if not success:
            settled = self._box_by_interior_point(gu)
            if settled is not None:
                dX, w, lam, steps = settled
                iterations, success, factor = iterations + steps, True, None
        if warm is not None:
            warm.solver = {"multipliers": lam, "generation": warm.generation}
            if factor is not None:
                warm.solver["factor"] = (free, factor)
        if factor is not None:
            # (count_nonzero: 0.3 against 1.0 us of ndarray.all.)
            self.path["free" if np.count_nonzero(free) == free.size
                      else "active"] += 1
        du = w if self.C_inv is None else w @ self.C_inv.T
        z, finite_z, _ = stacked_solution(qp.z_bar, dX, du, lam)
        success = success and finite_z
        return SolveResult(z=z, y=None, success=success,
                           iterations=int(iterations),
                           status="solved" if success else
                           "active set did not settle")

    def _stage_vectors(self):
        """Views (no copies) of the QP's vectors in stage blocks: the cost
        gradients gx (N+1, nx) and gu (N, nu, in u), the initial gap and
        the defects (N, nx), the limits' lower and upper (N, nc). Made
        once: the QP writes its vectors in place."""
        qp = self.qp
        if self._views is not None and self._views[0] is qp.q and \
                self._views[1] is qp.lower and self._views[2] is qp.upper:
            return self._views[3]
        N, nx, nu, nc = qp.N, qp.model.nx, qp.model.nu, qp.nc
        inputs = (N + 1) * nx
        views = (qp.q[:inputs].reshape(N + 1, nx),
                 qp.q[inputs:].reshape(N, nu), qp.lower[:nx],
                 qp.lower[nx:inputs].reshape(N, nx),
                 qp.lower[inputs:].reshape(N, nc),
                 qp.upper[inputs:].reshape(N, nc))
        self._views = (qp.q, qp.lower, qp.upper, views)
        return views

    def _interior_point(self, gu, C):
        """`kernels.interior_point_solve` on the QP with the input
        gradient `gu` and the limits' rows `C` (counted in
        ``path["interior_point"]``): (dX, du, multipliers, iterations,
        polished)."""
        gx, _, gap, defects, lower, upper = self._stage_vectors()
        self.path["interior_point"] += 1
        dX, du, lam, steps, _, polished = interior_point_solve(
            *self._blocks, gx, gu, gap, defects, C, lower, upper,
            self.INTERIOR_POINT_ITERATIONS, self.INTERIOR_POINT_TOLERANCE,
            self.POLISH_TOLERANCE, self.INTERIOR_POINT_POLISH_ITERATIONS)
        return dX, du, lam, steps, polished

    def _box_by_interior_point(self, gu):
        """The box QP whose active set did not settle (seen in
        `six-agents`, a unicycle whose clearance rows bind for seconds), by
        the compiled interior point in the box's variables w (limits rows
        the identity) and its polish: (dX, w, multipliers, iterations) when
        the polish settles (exact), else None (a failed step). No Clarabel
        here: its polish works in the inputs, not in w (`gu`: the input
        gradient in w)."""
        dX, w, lam, steps, polished = self._interior_point(gu,
                                                           self._box_rows)
        ok = polished and bool(np.all(np.isfinite(dX))) and bool(
            np.all(np.isfinite(w)))
        return (dX, w, lam, int(steps)) if ok else None

    def _solve_polytope(self, z_guess, warm):
        """`solve` for general limits (the factor kept is the one of the
        unconstrained problem, used while no row binds)."""
        saved, lam, factor = self._warm_start(warm, self.qp.nc)
        try:
            dX, du, lam, iterations, settled, factor, correction = \
                self._polytope(lam, factor, min(self.max_iterations,
                                                self.POLYTOPE_ITERATIONS),
                               saved.get("correction"))
        except np.linalg.LinAlgError:  # a singular Quu: no solution here
            saved.clear()
            return SolveResult(z=z_guess, y=None, success=False,
                               iterations=0, status="singular Riccati step")
        handed_off = not settled
        if handed_off:
            correction = None  # the interior point's: nothing to repeat
            result, dX, du, lam = self._solve_by_interior_point(
                z_guess, iterations, factor)
            settled = lam is not None
            if not settled:  # Clarabel's own solution, no multipliers
                if warm is not None:  # none to shift into the next step
                    warm.solver = {"generation": warm.generation,
                                   "factor": factor, "multipliers": None}
                return result
            iterations = result.iterations
        z, _, held = stacked_solution(self.qp.z_bar, dX, du, lam)
        if not handed_off:
            self.path["active" if held else "free"] += 1
        if warm is not None:
            warm.solver = {"generation": warm.generation, "factor": factor,
                           "multipliers": lam, "correction": correction}
        return SolveResult(z=z, y=None, success=True,
                           iterations=int(iterations), status="solved")

    def _polytope(self, mu, factor, max_iterations, correction=None):
        """`kernels.corrected_polytope_active_set_solve` on the QP from the
        multipliers `mu` (N, nc), the unconstrained factor (or None) and
        the previous step's correction of its first guess (or None):
        (dX, du, mu, iterations, settled, factor or None, this solve's
        correction or None)."""
        gx, gu, gap, defects, lower, upper = self._stage_vectors()
        have_factor = factor is not None
        if factor is None:  # typed placeholders; have_factor=False
            factor = self._no_factor()
        if correction is None:  # none: zeros (never written into)
            if self._no_correction is None or \
                    self._no_correction.shape != mu.shape:
                self._no_correction = np.zeros(mu.shape, dtype=np.int8)
            correction = self._no_correction
        dX, du, mu, iterations, success, factor, have_factor, correction = \
            corrected_polytope_active_set_solve(
                *self._blocks, gx, gu, gap, defects, self.C, lower, upper,
                mu, max_iterations, factor, have_factor, correction)
        settled = success and finite(dX, du)
        return (dX, du, mu, iterations, settled,
                factor if have_factor else None,
                correction if settled else None)

    #: Iterations of the active set on general limits before the QP goes
    #: to the interior point (the first iteration with held rows about
    #: 0.18 ms, each further one about 0.09: only the stages whose held
    #: rows changed are redone; the interior point with its polish about
    #: 1.6). On the team's first 500 steps, the thesis' overlapping start
    #: (rotors at their limits over most of the horizon), every QP that
    #: settles takes at most 7 (`kernels._next_guess`; 1-3 for most), 2
    #: (full RTI) and 5 (default interval) cycle and go on.
    POLYTOPE_ITERATIONS = 8

    #: Relative distance (1 + |bound|) within which a row of the fallback's
    #: solution counts as held, for the active set's polish.
    HELD_TOLERANCE = 1e-6
    #: Iterations of the polish (from the right guess it settles in one).
    POLISH_ITERATIONS = 5
    #: Iterations and relative tolerance of the compiled interior point;
    #: its error from which its held rows start the polish, and the
    #: polish's iterations there (on the hand-offs of `team`: 116 of 117
    #: polished with 1e-7 and 3, as with 1e-6 and 5, at 2.8 against 5.0
    #: ms p95; 73 with 1e-8).
    INTERIOR_POINT_ITERATIONS = 25
    INTERIOR_POINT_TOLERANCE = 1e-9
    POLISH_TOLERANCE = 1e-7
    INTERIOR_POINT_POLISH_ITERATIONS = 3

    def _solve_by_interior_point(self, z_guess, iterations, factor):
        """The same QP by an interior point method: the primal-dual active
        set is fast but, for limits that are no box, not guaranteed to
        settle: at the thesis' overlapping start (rotors at their limits
        over most of the horizon) a guess a few rows off can swing over
        hundreds of rows and cycle between two guesses. The rows an
        interior point's solution holds then start the active set again
        (polish): settled, it gives the exact solution and the multipliers
        that warm-start the next step, which without them started cold and
        cycled again (208 of the first 2000 steps of `team` were handed on
        in a row, 40 with the polish).

        First the compiled interior point in Riccati form
        (`kernels.interior_point_solve`, ``path["interior_point"]``): 7
        iterations (median) of one Riccati factor each, polished inside
        (about 2 ms). Its own iterate is not used: near the solution its
        residuals stall (the barrier's Hessian grows ill-conditioned) at a
        cost up to 1e-3 relative above the optimum on the hand-offs of
        `team`, so a QP whose polish does not settle goes to the
        ``fallback`` backend (Clarabel through a `MathematicalProgram`,
        built at its first use, 20-30 ms; ``path["clarabel"]``), whose
        held rows (within `HELD_TOLERANCE`) are polished in turn. Returns
        (result, dX, du, multipliers), the last three None when neither
        polish settled (then `result` is the fallback's; without a
        fallback a failed solve)."""
        qp = self.qp
        N, nx, nu = qp.N, qp.model.nx, qp.model.nu
        _, gu, _, _, lower, upper = self._stage_vectors()
        dX, du, lam, steps, polished = self._interior_point(gu, self.C)
        iterations += int(steps)
        if polished:
            return SolveResult(
                z=qp.z_bar + np.concatenate([dX.ravel(), du.ravel()]),
                y=None, success=True, iterations=int(iterations),
                status="solved"), dX, du, lam
        if self._fallback is None:
            return SolveResult(z=z_guess, y=None, success=False,
                               iterations=int(iterations),
                               status="interior point not polished"), \
                None, None, None
        if self._fallback_backend is None:
            self._fallback_backend = self._fallback(self.qp)
        self.path["clarabel"] += 1
        result = self._fallback_backend.solve(z_guess, None)
        result.iterations += int(iterations)
        if not result.success or not np.all(np.isfinite(result.z)):
            return result, None, None, None
        rows = (result.z - qp.z_bar)[(N + 1) * nx:].reshape(N, nu) @ \
            self.C.T
        held = np.where(
            rows > upper - self.HELD_TOLERANCE * (1.0 + np.abs(upper)),
            1, np.where(rows < lower + self.HELD_TOLERANCE * (
                1.0 + np.abs(lower)), -1, 0)).astype(np.int8)
        polished = self._polish(held, factor)
        if polished is None:
            return result, None, None, None
        return (result, *polished)

    def _polish(self, held, factor):
        """The active set from the rows ``held`` (N, nc: +1 at the upper
        limit, -1 at the lower one, 0 free): (dX, du, multipliers) when it
        settles, else None."""
        *_, lower, upper = self._stage_vectors()
        try:
            dX, du, lam, _, settled, _, _ = self._polytope(
                held_guess(held, lower, upper), factor,
                self.POLISH_ITERATIONS)
        except np.linalg.LinAlgError:
            return None
        return (dX, du, lam) if settled else None
