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
  (`UpdateCoefficients`: one cost per stage block, the dynamics as one
  sparse equality, both matrices only when they changed), solved by
  Drake's `OsqpSolver` (scaled variables, polished) or `ClarabelSolver`.
  The reference path for the QP.
* ``ipopt``, ``snopt``: the full nonlinear program (RK4 defects as
  nonlinear constraints, the least-squares cost as written), built once as
  a `MathematicalProgram` in scaled deviations from the shifted plan and
  solved to convergence every step (`NlpBackend`).
"""


import numpy as np
import osqp
import scipy.sparse as sparse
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
    SolverOptions,
)

from bearing_formation.systems.mpc.ocp import rk4_step, rk4_values
from bearing_formation.systems.mpc.result import SolveResult, SolverFailure
from bearing_formation.systems.mpc.riccati import RiccatiBackend

QP_SOLVERS = ("riccati", "osqp", "drake-osqp", "clarabel")
NLP_SOLVERS = ("ipopt", "snopt")
SOLVERS = ("auto",) + QP_SOLVERS + NLP_SOLVERS


class OsqpBackend:
    """Persistent OSQP workspace with primal and dual warm start.

    ADMM at eps 1e-6 on these QPs takes 700-1600 iterations a step of
    uav-uav; 400, the limit this backend had, failed 24 of its first 100
    steps, and all of them once the clearance row's weight 1e6 binds.
    Neither a diagonal variable scaling (OSQP's Ruiz equilibration already
    does it) nor adaptive_rho_interval changed that, so the limit is 4000:
    correct, and slow (about 60 ms a step); the Riccati backend is the fast
    one."""

    RHO = 0.1  # OSQP's default step size, where every solve starts

    def __init__(self, qp, eps_abs=1e-6, eps_rel=1e-6, max_iter=4000):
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

    The gap and dynamics rows are one sparse `LinearEqualityConstraint`:
    Drake gives Clarabel a `LinearConstraint` row with equal bounds as two
    inequalities, which made its KKT matrix a third larger and cost it
    two more iterations (a step 17.9 -> 8.9 ms CPU).

    For OSQP the variables are scaled by 1/sqrt of the Hessian's diagonal
    (`SetVariableScaling`), which Drake's OSQP interface applies: with
    weights spanning six orders of magnitude, that and an adaptive step
    size updated every 25 iterations halve the ADMM iterations. Drake
    sets up a new OSQP workspace every solve and takes no dual warm
    start, so ADMM is stopped early (eps 1e-4 from rho 0.01: 75-125
    iterations) and the solution polished on the active set it found:
    exact in about 99 % of the recorded steps, off by up to 1.5e-3
    relative in the rest (a step 14.0 -> 9.3 ms CPU)."""

    #: OSQP settings (Drake's names): see the class docstring.
    OSQP_OPTIONS = {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 20000,
                    "polishing": 1, "rho": 0.01, "adaptive_rho_interval": 25}
    #: Iterative refinement costs a third of Clarabel's time here; without
    #: it the recorded steps stay within 1e-7 of the exact solutions. Steps
    #: of 0.999 of the way to the boundary (0.99 by default) save about
    #: one interior-point iteration in 13. One pass of Clarabel's Ruiz
    #: equilibration instead of 10 (its default) leaves the cost's scale
    #: alone: 8 iterations instead of 11 on the recorded uav-uav steps,
    #: as close to the exact solutions.
    CLARABEL_OPTIONS = {"iterative_refinement_enable": False,
                        "max_step_fraction": 0.999,
                        "equilibrate_max_iter": 1}

    def __init__(self, qp, solver="drake-osqp", options=None):
        self.qp = qp
        self.prog = MathematicalProgram()
        self.z = self.prog.NewContinuousVariables(qp.n, "z")
        self._build_blocks(qp.P_layout.csc())
        self.linear = self.prog.AddLinearCost(qp.q, 0.0, self.z)
        self.costs = [self.prog.AddQuadraticCost(
            np.eye(index.size), np.zeros(index.size), self.z[index],
            is_convex=True) for index in self._block_index]
        # The gap and dynamics rows as equalities (Clarabel makes a
        # `LinearConstraint` row with equal bounds two inequalities), the
        # input rows as inequalities.
        A = qp.A_layout.csc()
        self._n_eq = n_eq = (qp.N + 1) * qp.model.nx
        self._eq_rows = _RowBlock(A, 0, n_eq)
        self._in_rows = _RowBlock(A, n_eq, qp.m)
        self.equality = self.prog.AddLinearEqualityConstraint(
            self._eq_rows.matrix(A.data), qp.lower[:n_eq], self.z)
        self.inputs = self.prog.AddLinearConstraint(
            self._in_rows.matrix(A.data), qp.lower[n_eq:], qp.upper[n_eq:],
            self.z)
        self._written_P = None  # values of the Hessian's CSC data written
        self._written_A = None
        self.scale = np.ones(qp.n)  # z = scale * (solver's variables)
        self._scaled = solver != "clarabel"
        self.solver = OsqpSolver() if self._scaled else ClarabelSolver()
        self.options = SolverOptions()
        defaults = self.OSQP_OPTIONS if self._scaled else self.CLARABEL_OPTIONS
        for name, value in dict(defaults, **(options or {})).items():
            self.options.SetOption(self.solver.solver_id(), name, value)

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
            n_eq = self._n_eq
            if self._written_A is None or not np.array_equal(
                    A.data, self._written_A):
                self.equality.evaluator().UpdateCoefficients(
                    self._eq_rows.matrix(A.data), qp.lower[:n_eq])
                self.inputs.evaluator().UpdateCoefficients(
                    self._in_rows.matrix(A.data), qp.lower[n_eq:],
                    qp.upper[n_eq:])
                self._written_A = A.data.copy()
            else:
                self.equality.evaluator().set_bounds(qp.lower[:n_eq],
                                                     qp.upper[:n_eq])
                self.inputs.evaluator().set_bounds(qp.lower[n_eq:],
                                                   qp.upper[n_eq:])
            result = self.solver.Solve(
                self.prog, (z_guess - qp.z_bar) / self.scale, self.options)
        except RuntimeError as error:  # Drake rejects the data or fails
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                                f"{error}") from error
        z = qp.z_bar + result.GetSolution(self.z)  # (unscaled by Drake)
        return SolveResult(z=z, y=None, success=result.is_success(),
                           iterations=0,
                           status=str(result.get_solution_result()))


class _RowBlock:
    """Rows r0..r1-1 of a CSC matrix of fixed sparsity: its CSC structure
    and where its entries sit in the whole matrix's data."""

    def __init__(self, A, r0, r1):
        ids = sparse.csc_matrix((np.arange(1.0, A.nnz + 1), A.indices,
                                 A.indptr), shape=A.shape)[r0:r1].tocsc()
        ids.sort_indices()
        self.positions = ids.data.astype(int) - 1
        self.indices, self.indptr, self.shape = ids.indices, ids.indptr, \
            ids.shape

    def matrix(self, data):
        """The block from the whole matrix's CSC `data`."""
        return sparse.csc_matrix((data[self.positions], self.indices,
                                  self.indptr), shape=self.shape)


def _stages(values, k0, k1, N):
    """Per-stage entries (first axis N) of stages k0..k1-1; held ones (and
    flags such as ``clearance_far``) whole."""
    return {key: (value[k0:k1] if np.ndim(value) and value.shape[0] == N
                  else value)
            for key, value in values.items()}


class NlpBackend:
    """The full nonlinear program, one `MathematicalProgram` built once:

        min  sum_k 1/2 ||r_k(x_k, u_k)||^2_W + 1/2 ||r_N(x_N)||^2_WN
        s.t. x_0 = x_hat,  x_{k+1} = RK4(x_k, u_k),  lc <= C u_k <= uc,

    solved to convergence every step by IPOPT or SNOPT, warm-started from
    the shifted plan.

    The unknowns are scaled deviations w from that plan, z = z_ref + s * w,
    with s = 1/sqrt of the Gauss-Newton Hessian's diagonal at the guess:
    the cost's Hessian in w is about the identity, where IPOPT's
    limited-memory and SNOPT's quasi-Newton Hessians start (Drake gives
    neither solver exact Hessians, and its IPOPT takes no variable
    scaling): about 6 IPOPT iterations a step (36 for the unscaled QP of
    the same step). The defects are divided by the scale of x_{k+1}.

    The stages are evaluated in blocks of ``stages_per_block``: one Python
    defect constraint (gradient sparsity declared) and one cost per
    block, vectorised over its stages. Drake passes an evaluator the
    AutoDiff identity over all its variables and takes back a dense
    gradient, so one evaluator over the whole horizon (1292 variables, 972
    defects for the quadrotor) costs 88 ms an evaluation in conversions
    alone; blocks keep that linear in N. Every step only the parameters,
    the bounds (`set_bounds`, `UpdateCoefficients`) and the guess change.
    Failures (the solver's or Drake's) raise `SolverFailure`.
    """

    #: Options a solver gets unless ``options`` say otherwise. IPOPT's
    #: linear solver SPRAL: its default (matching-based) scaling re-analyses
    #: the matrix at every factorisation, and the problem is scaled
    #: already; its default supernode amalgamation (nemin 32) makes dense
    #: fronts of this banded KKT matrix (a step 320 -> 180 ms of CPU).
    DEFAULT_OPTIONS = {"ipopt": {"print_level": 0, "spral_scaling": "none",
                                 "spral_nemin": 2},
                       "snopt": {}}

    def __init__(self, qp, solver="ipopt", stages_per_block=5, options=None):
        if solver not in NLP_SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(NLP_SOLVERS)}"
                             f"; got {solver!r}")
        if isinstance(stages_per_block, bool) or not isinstance(
                stages_per_block, int) or stages_per_block < 1:
            raise ValueError(f"stages_per_block must be a positive integer, "
                             f"got {stages_per_block!r}")
        self.qp = qp
        model, N, nx, nu = qp.model, qp.N, qp.model.nx, qp.model.nu
        self.params = self.reference = None
        self.z_ref = np.zeros(qp.n)
        self.scale = np.ones(qp.n)
        prog = self.prog = MathematicalProgram()
        self.w = prog.NewContinuousVariables(qp.n, "w")
        self.initial = prog.AddBoundingBoxConstraint(
            np.zeros(nx), np.zeros(nx), self.w[:nx])
        self._u = slice((N + 1) * nx, qp.n)
        self._C = sparse.block_diag(
            [np.asarray(model.input_matrix, dtype=float)] * N, format="csc")
        self._input_lower = np.tile(model.input_lower, N)
        self._input_upper = np.tile(model.input_upper, N)
        self.inputs = prog.AddLinearConstraint(
            self._C, self._input_lower, self._input_upper, self.w[self._u])
        for k0 in range(0, N, stages_per_block):
            k1 = min(N, k0 + stages_per_block)
            K = k1 - k0
            # The block's variables: x_k0..x_k1, then u_k0..u_{k1-1}.
            index = np.concatenate([
                qp.x_offsets[k0] + np.arange((K + 1) * nx),
                qp.u_offsets[k0] + np.arange(K * nu)])
            binding = prog.AddConstraint(
                _identity_autodiff(self._defects(k0, k1, index)),
                np.zeros(K * nx), np.zeros(K * nx), self.w[index])
            binding.evaluator().SetGradientSparsityPattern(
                self._defect_pattern(K))
            prog.AddCost(_identity_autodiff(self._cost(k0, k1, index), True),
                         self.w[index])
        self.solver = SnoptSolver() if solver == "snopt" else IpoptSolver()
        self.options = SolverOptions()
        for name, value in dict(self.DEFAULT_OPTIONS[solver],
                                **(options or {})).items():
            self.options.SetOption(self.solver.solver_id(), name, value)

    def _defect_pattern(self, K):
        """(row, column) of the nonzeros of a block's defect Jacobian."""
        qp = self.qp
        nx, nu = qp.model.nx, qp.model.nu
        pattern = []
        for j in range(K):
            for i in range(nx):
                row = j * nx + i
                pattern += [(row, j * nx + int(c))
                            for c in np.flatnonzero(qp.Ad_pattern[i])]
                pattern += [(row, (K + 1) * nx + j * nu + int(c))
                            for c in np.flatnonzero(qp.Bd_pattern[i])]
                pattern.append((row, (j + 1) * nx + i))
        return pattern

    def _unscale(self, index, K, w):
        """(X (K+1, nx), U (K, nu)) of a block and their scales."""
        nx, nu = self.qp.model.nx, self.qp.model.nu
        s = self.scale[index]
        z = self.z_ref[index] + s * w
        n_x = (K + 1) * nx
        return (z[:n_x].reshape(K + 1, nx), z[n_x:].reshape(K, nu),
                s[:n_x].reshape(K + 1, nx), s[n_x:].reshape(K, nu))

    def _defects(self, k0, k1, index):
        qp = self.qp
        nx, nu, K = qp.model.nx, qp.model.nu, k1 - k0

        def evaluate(w, gradient):
            X, U, sX, sU = self._unscale(index, K, w)
            p = _stages(self.params, k0, k1, qp.N)
            if not gradient:
                F = rk4_values(qp.model, X[:-1], U, p, qp.h)
                return ((X[1:] - F) / sX[1:]).ravel(), None
            F, Ad, Bd = rk4_step(qp.model, X[:-1], U, p, qp.h)
            inverse = (1.0 / sX[1:])[:, :, None]
            J = np.zeros((K, nx, index.size))
            stages = np.arange(K)
            # d/dw of (x_{k+1} - F(x_k, u_k)) / s_{x_{k+1}}, stage by stage.
            columns = stages[:, None] * nx + np.arange(nx)
            J[stages[:, None], :, columns] = np.swapaxes(
                -Ad * sX[:-1, None, :] * inverse, 1, 2)
            columns = (K + 1) * nx + stages[:, None] * nu + np.arange(nu)
            J[stages[:, None], :, columns] = np.swapaxes(
                -Bd * sU[:, None, :] * inverse, 1, 2)
            columns = (stages[:, None] + 1) * nx + np.arange(nx)
            J[stages[:, None], np.arange(nx), columns] = 1.0
            return ((X[1:] - F) / sX[1:]).ravel(), J.reshape(K * nx, -1)
        return evaluate

    def _cost(self, k0, k1, index):
        qp = self.qp
        nx, K = qp.model.nx, k1 - k0
        terminal = k1 == qp.N

        def evaluate(w, gradient):
            X, U, sX, sU = self._unscale(index, K, w)
            ref = _stages(self.reference, k0, k1, qp.N)
            r, Jx, Ju = qp.model.stage_residuals(X[:-1], U, ref)
            Wr = qp.W * r
            cost = 0.5 * np.sum(r * Wr)
            gx = np.zeros((K + 1, nx))
            gx[:-1] = np.einsum("kr,krn->kn", Wr, Jx)
            gu = np.einsum("kr,krn->kn", Wr, Ju)
            if terminal:
                rN, JN = qp.model.terminal_residuals(X[-1], self.reference)
                WrN = qp.WN * rN
                cost += 0.5 * rN @ WrN
                gx[-1] = JN.T @ WrN
            return cost, np.concatenate([(gx * sX).ravel(),
                                         (gu * sU).ravel()])
        return evaluate

    def _gauss_newton_scale(self, X, U, reference):
        """1/sqrt of the diagonal of J^T W J (floored) at the plan."""
        qp = self.qp
        _, Jx, Ju = qp.model.stage_residuals(X[:-1], U, reference)
        _, JN = qp.model.terminal_residuals(X[-1], reference)
        dx = np.zeros((qp.N + 1, qp.model.nx))
        dx[:-1] = np.einsum("r,krn->kn", qp.W, Jx**2)
        dx[-1] = qp.WN @ JN**2
        du = np.einsum("r,krn->kn", qp.W, Ju**2)
        d = np.concatenate([dx.ravel(), du.ravel()])
        return 1.0 / np.sqrt(np.maximum(d, 1e-6 * max(d.max(), 1.0)))

    def solve(self, z_guess, y_guess, x0, params, reference):
        qp, nx = self.qp, self.qp.model.nx
        self.params, self.reference = params, reference
        try:
            self.z_ref = np.array(z_guess, dtype=float)
            self.scale = self._gauss_newton_scale(*qp.split(self.z_ref),
                                                  reference)
            gap = (x0 - self.z_ref[:nx]) / self.scale[:nx]
            self.initial.evaluator().set_bounds(gap, gap)
            applied = self._C @ self.z_ref[self._u]
            self.inputs.evaluator().UpdateCoefficients(
                (self._C @ sparse.diags(self.scale[self._u])).tocsc(),
                self._input_lower - applied, self._input_upper - applied)
            result = self.solver.Solve(self.prog, np.zeros(qp.n),
                                       self.options)
        except RuntimeError as error:  # Drake rejects the data or fails
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                                f"{error}") from error
        z = self.z_ref + self.scale * result.GetSolution(self.w)
        return SolveResult(z=z, y=None, success=result.is_success(),
                           iterations=0,
                           status=str(result.get_solution_result()))


def _identity_autodiff(evaluate, scalar=False):
    """Wraps evaluate(values, gradient) -> (value, jacobian) for Drake: a
    function of float or AutoDiffXd arrays (a scalar for a cost, a
    vector for a constraint). Drake's NLP solvers pass the identity as the
    inputs' derivatives; any other is chained (for other callers)."""
    def function(v):
        if v.dtype == float:
            value = evaluate(v, False)[0]
            return float(value) if scalar else value
        value, jacobian = evaluate(ExtractValue(v).ravel(), True)
        jacobian = np.atleast_2d(jacobian)
        derivatives = ExtractGradient(v)
        if derivatives.shape != (v.size, v.size) or not np.array_equal(
                derivatives, np.eye(v.size)):
            jacobian = jacobian @ derivatives
        result = InitializeAutoDiff(np.atleast_1d(value), jacobian).ravel()
        return result[0] if scalar else result
    return function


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
