"""Backends that solve a `MultipleShootingQp`.

* ``riccati`` (the default of every follower): exact, a primal-dual
  active-set method whose iterations are Riccati solves (`riccati.py`),
  with the prediction model and the horizon sweeps compiled.
* ``osqp``: one persistent OSQP workspace per MPC; every step rewrites q,
  bounds and the values of P and A (fixed sparsity) and warm starts primal
  and dual from the shifted previous solution.
* ``auto``: the follower's own choice (its ``DEFAULT_SOLVER``).
* ``drake-osqp``, ``clarabel``: the same QP as one Drake
  `MathematicalProgram`, built once and updated in place
  (`UpdateCoefficients`), solved by Drake's `OsqpSolver` or
  `ClarabelSolver`. The reference path for the QP.
* ``ipopt``, ``snopt``: the full nonlinear program (RK4 defects as
  nonlinear constraints, the least-squares cost as written), built once as a
  `MathematicalProgram` whose costs and constraints read the current
  parameters, solved to convergence every step. For reference: slow.
"""

import numpy as np
import osqp
from pydrake.autodiffutils import (
    ExtractGradient,
    ExtractValue,
    InitializeAutoDiff,
)
from pydrake.solvers import (
    ClarabelSolver,
    IpoptSolver,
    MathematicalProgram,
    OsqpSolver,
    SnoptSolver,
)

from bearing_formation.systems.mpc.ocp import rk4_step
from bearing_formation.systems.mpc.result import SolveResult, SolverFailure
from bearing_formation.systems.mpc.riccati import RiccatiBackend

QP_SOLVERS = ("riccati", "osqp", "drake-osqp", "clarabel")
NLP_SOLVERS = ("ipopt", "snopt")
SOLVERS = ("auto",) + QP_SOLVERS + NLP_SOLVERS


class OsqpBackend:
    """Persistent OSQP workspace with primal and dual warm start."""

    RHO = 0.1  # OSQP's default step size, where every solve starts

    def __init__(self, qp, eps_abs=1e-6, eps_rel=1e-6, max_iter=400):
        self.qp = qp
        self.solver = osqp.OSQP()
        self.solver.setup(
            qp.P_layout.csc(), qp.q, qp.A_layout.csc(), qp.lower, qp.upper,
            verbose=False, eps_abs=eps_abs, eps_rel=eps_rel,
            max_iter=max_iter, polishing=False, warm_starting=True,
            adaptive_rho=True, check_termination=5, rho=self.RHO)
        self._rho_moved = False  # scratch: the workspace's rho adapted

    def solve(self, z_guess, y_guess, warm=None):
        """One QP, warm-started from z_guess and the duals y_guess. The
        workspace is scratch: matrices are rewritten when they differ from
        the previous call's (``qp.matrices_changed``) and the adaptive step
        size restarts at RHO, so a result depends on its arguments only."""
        qp = self.qp
        try:
            if self._rho_moved:
                self.solver.update_settings(rho=self.RHO)
            if qp.matrices_changed:
                self.solver.update(q=qp.q, l=qp.lower, u=qp.upper,
                                   Px=qp.P_layout.data(),
                                   Ax=qp.A_layout.data())
            else:  # same KKT matrix: no factorisation
                self.solver.update(q=qp.q, l=qp.lower, u=qp.upper)
            dz = z_guess - qp.z_bar
            if y_guess is None:
                self.solver.warm_start(x=dz)
            else:
                self.solver.warm_start(x=dz, y=y_guess)
            result = self.solver.solve(raise_error=False)
        except ValueError as error:  # OSQP rejects the data (e.g. NaN)
            raise SolverFailure(f"osqp: {error}") from error
        self._rho_moved = result.info.rho_updates > 0
        status = str(result.info.status)
        success = result.info.status_val in (1, 2)  # solved (inaccurate)
        return SolveResult(z=qp.z_bar + np.asarray(result.x, dtype=float),
                           y=np.asarray(result.y, dtype=float).copy(),
                           success=success, iterations=int(result.info.iter),
                           status=status)


class DrakeQpBackend:
    """The QP as one MathematicalProgram, built once, updated in place.

    The Hessian is block diagonal by stage (stage k couples x_k and u_k):
    one `QuadraticCost` per stage block and one `LinearCost` for q, so that
    Drake hands the solver a sparse Hessian (one dense n x n cost made
    every step cost tens of milliseconds in copies and conversions). A
    block or the constraint matrix is rewritten (`UpdateCoefficients`)
    only when its values differ from those last written; the bounds and q
    every step.

    For OSQP the variables are scaled by 1/sqrt of the Hessian's diagonal
    (`SetVariableScaling`), which Drake's OSQP interface applies: with
    weights spanning six orders of magnitude, a third fewer ADMM
    iterations and closer agreement with the exact solution."""

    def __init__(self, qp, solver="drake-osqp"):
        from pydrake.solvers import SolverOptions
        self.qp = qp
        self.prog = MathematicalProgram()
        self.z = self.prog.NewContinuousVariables(qp.n, "z")
        self._build_blocks(qp.P_layout.csc())
        self.linear = self.prog.AddLinearCost(qp.q, 0.0, self.z)
        self.costs = [self.prog.AddQuadraticCost(
            np.eye(index.size), np.zeros(index.size), self.z[index],
            is_convex=True) for index in self._block_index]
        self.constraint = self.prog.AddLinearConstraint(
            qp.A_layout.csc(), qp.lower, qp.upper, self.z)
        self._written_P = None  # values of the Hessian's CSC data written
        self._written_A = None
        self.scale = np.ones(qp.n)  # z = scale * (solver's variables)
        self._scaled = solver != "clarabel"
        self.solver = OsqpSolver() if self._scaled else ClarabelSolver()
        self.options = SolverOptions()
        if self._scaled:
            for name, value in (("eps_abs", 1e-6), ("eps_rel", 1e-6),
                                ("max_iter", 20000), ("polishing", 0),
                                ("adaptive_rho_interval", 25)):
                self.options.SetOption(OsqpSolver.id(), name, value)

    def _build_blocks(self, upper):
        """Maps the CSC data of the Hessian's upper triangle onto dense
        per-stage blocks: `_block_index` (variables of each block),
        `_data_to_block` (block, row, column of each stored entry)."""
        qp = self.qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        n_x = (N + 1) * nx
        i = np.arange(qp.n)
        stage = np.where(i < n_x, i // nx, (i - n_x) // nu)
        self._block_index = [np.flatnonzero(stage == k)
                             for k in range(N + 1)]
        # A block lists its states, then its inputs, in the order of z.
        position = np.empty(qp.n, dtype=int)
        for index in self._block_index:
            position[index] = np.arange(index.size)
        rows = upper.indices
        cols = np.repeat(np.arange(qp.n), np.diff(upper.indptr))
        if np.any(stage[rows] != stage[cols]):
            raise AssertionError("the QP Hessian couples two stages")
        self._structure = (upper.indptr.copy(), upper.indices.copy())
        self._data_to_block = (stage[rows], position[rows], position[cols])
        self._block_size = max(index.size for index in self._block_index)

    def _write_hessian(self, upper):
        if not (np.array_equal(upper.indptr, self._structure[0])
                and np.array_equal(upper.indices, self._structure[1])):
            self._build_blocks(upper)
            self._written_P = None
        if self._written_P is not None and np.array_equal(
                upper.data, self._written_P):
            return
        m = self._block_size
        blocks = np.zeros((len(self._block_index), m, m))
        k, r, c = self._data_to_block
        blocks[k, r, c] = upper.data
        blocks[k, c, r] = upper.data
        for cost, index, block in zip(self.costs, self._block_index, blocks):
            size = index.size
            cost.evaluator().UpdateCoefficients(
                block[:size, :size], np.zeros(size), 0.0, True)
        self._written_P = upper.data.copy()
        if self._scaled:
            d = upper.diagonal()
            self.scale = 1.0 / np.sqrt(np.maximum(d, 1e-6 * d.max()))
            for variable, scale in zip(self.z, self.scale):
                self.prog.SetVariableScaling(variable, float(scale))

    def solve(self, z_guess, y_guess, warm=None):
        qp = self.qp
        try:
            self._write_hessian(qp.P_layout.csc())
            self.linear.evaluator().UpdateCoefficients(qp.q, 0.0)
            A = qp.A_layout.csc()
            if self._written_A is None or not np.array_equal(
                    A.data, self._written_A):
                self.constraint.evaluator().UpdateCoefficients(
                    A, qp.lower, qp.upper)
                self._written_A = A.data.copy()
            else:
                self.constraint.evaluator().set_bounds(qp.lower, qp.upper)
            result = self.solver.Solve(
                self.prog, (z_guess - qp.z_bar) / self.scale, self.options)
        except RuntimeError as error:  # Drake rejects the data or fails
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                                f"{error}") from error
        z = qp.z_bar + result.GetSolution(self.z)  # (unscaled by Drake)
        return SolveResult(z=z, y=None, success=result.is_success(),
                           iterations=0,
                           status=str(result.get_solution_result()))


def _stage_params(params, k, N):
    return {key: (value[k:k + 1] if value.shape[0] == N else value)
            for key, value in params.items()}


def _autodiff_function(evaluate, scalar=False):
    """Wraps evaluate(values) -> (value, jacobian) for Drake: returns a
    function that accepts float or AutoDiffXd arrays (a scalar for a
    cost, a vector for a constraint)."""
    def function(v):
        if v.dtype == float:
            return evaluate(v)[0]
        value, jacobian = evaluate(ExtractValue(v).ravel())
        result = InitializeAutoDiff(np.atleast_1d(value),
                                    np.atleast_2d(jacobian)
                                    @ ExtractGradient(v)).ravel()
        return result[0] if scalar else result
    return function


class NlpBackend:
    """The full nonlinear program, built once; reads `self.params`."""

    def __init__(self, qp, solver="ipopt"):
        self.qp = qp
        model, N, nx, nu = qp.model, qp.N, qp.model.nx, qp.model.nu
        self.params, self.reference = None, None
        prog = self.prog = MathematicalProgram()
        self.X = prog.NewContinuousVariables(N + 1, nx, "x")
        self.U = prog.NewContinuousVariables(N, nu, "u")
        self.initial = prog.AddBoundingBoxConstraint(
            np.zeros(nx), np.zeros(nx), self.X[0])
        C = np.asarray(model.input_matrix, dtype=float)
        for k in range(N):
            prog.AddLinearConstraint(C, model.input_lower, model.input_upper,
                                     self.U[k])
            prog.AddConstraint(
                _autodiff_function(self._defect(k)), np.zeros(nx),
                np.zeros(nx),
                np.concatenate([self.X[k], self.U[k], self.X[k + 1]]))
            prog.AddCost(_autodiff_function(self._stage_cost(k), True),
                         np.concatenate([self.X[k], self.U[k]]))
        prog.AddCost(_autodiff_function(self._terminal_cost, True),
                     self.X[N])
        self.solver = SnoptSolver() if solver == "snopt" else IpoptSolver()

    def _defect(self, k):
        qp = self.qp
        nx, nu = qp.model.nx, qp.model.nu

        def evaluate(v):
            x, u, x_next = v[:nx], v[nx:nx + nu], v[nx + nu:]
            p = _stage_params(self.params, k, qp.N)
            predicted, Ad, Bd = rk4_step(qp.model, x[None], u[None], p, qp.h)
            jacobian = np.hstack([-Ad[0], -Bd[0], np.eye(nx)])
            return x_next - predicted[0], jacobian
        return evaluate

    def _stage_cost(self, k):
        qp = self.qp
        nx = qp.model.nx

        def evaluate(v):
            ref = _stage_params(self.reference, k, qp.N)
            r, Jx, Ju = qp.model.stage_residuals(v[None, :nx], v[None, nx:],
                                                 ref)
            J = np.concatenate([Jx[0], Ju[0]], axis=1)
            Wr = qp.W * r[0]
            return 0.5 * r[0] @ Wr, (J.T @ Wr)[None, :]
        return evaluate

    def _terminal_cost(self, x):
        r, J = self.qp.model.terminal_residuals(x, self.reference)
        Wr = self.qp.WN * r
        return 0.5 * r @ Wr, (J.T @ Wr)[None, :]

    def solve(self, z_guess, y_guess, x0, params, reference):
        self.params, self.reference = params, reference
        self.initial.evaluator().set_bounds(x0, x0)
        X_guess, U_guess = self.qp.split(z_guess)
        self.prog.SetInitialGuess(self.X, X_guess)
        self.prog.SetInitialGuess(self.U, U_guess)
        try:
            result = self.solver.Solve(self.prog)
        except RuntimeError as error:
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                              f"{error}") from error
        z = np.concatenate([result.GetSolution(self.X).ravel(),
                            result.GetSolution(self.U).ravel()])
        return SolveResult(z=z, y=None, success=result.is_success(),
                           iterations=0,
                           status=str(result.get_solution_result()))


def make_backend(qp, solver):
    if solver == "osqp":
        return OsqpBackend(qp)
    if solver == "riccati":
        return RiccatiBackend(
            qp, fallback=lambda qp: DrakeQpBackend(qp, "clarabel"))
    if solver in ("drake-osqp", "clarabel"):
        return DrakeQpBackend(qp, solver)
    if solver in NLP_SOLVERS:
        return NlpBackend(qp, solver)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; "
                     f"got {solver!r}")
