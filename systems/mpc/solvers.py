"""Backends that solve a `MultipleShootingQp`.

* ``riccati`` (the default of every follower): exact, a primal-dual
  active-set method whose iterations are Riccati solves (`riccati.py`),
  with the prediction model and the horizon sweeps compiled.
* ``osqp``: one persistent OSQP workspace per MPC; every step rewrites q,
  bounds and the values of P and A (fixed sparsity) and warm starts primal
  and dual from the shifted previous solution.
* ``auto``: the follower's own choice (its ``DEFAULT_SOLVER``).
* ``drake-osqp``, ``clarabel``: the same QP, partially condensed (the
  states inside blocks of 4 stages eliminated), as one Drake
  `MathematicalProgram` built once and updated in place
  (`UpdateCoefficients`: one dense cost per block, the block dynamics as
  one sparse equality, the matrices only when they changed), solved by
  Drake's `OsqpSolver` (scaled variables, polished) or `ClarabelSolver`.
  The reference path for the QP.
* ``ipopt``, ``snopt``: the full nonlinear program, built once as a
  `MathematicalProgram` and solved to convergence every step, warm-started
  from the shifted plan: in single-shooting form, the inputs its only
  unknowns, cost and gradient from compiled code
  (`single_shooting.SingleShootingBackend`, what ``--mpc-solver`` runs);
  `NlpBackend`, the multiple-shooting form (RK4 defects as nonlinear
  constraints), is the reference it is checked against (4-6 times
  slower).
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
    """The QP, partially condensed, as one MathematicalProgram built once
    and updated in place.

    Condensing: the horizon is cut into blocks of ``stages_per_block``
    stages and the states inside a block are eliminated through its
    dynamics (x_{s+i} = E_i [x_s, u_s..u_{s+M-1}] + phi_i), so that the
    unknowns are the blocks' first states, x_N and every input; each block
    has one dense cost over (x_s, its inputs) and one dynamics equality to
    the next block's first state. The KKT matrices the solvers factorise
    shrink (quadrotor, N = 80: about 3400 rows to 1900 for Clarabel) and
    stay banded. The matrices of the condensed blocks (E_i, the block
    Hessians) are rebuilt when the QP's matrices change (every refresh of
    its Jacobians); the offsets phi_i, the linear cost and the bounds every
    step, vectorised over the blocks. The eliminated states of the
    solution are rolled out again from the blocks' first states and inputs.
    Measured on the 500 recorded uav-uav steps (solve CPU, interleaved
    with the uncondensed program): Clarabel 8 iterations of 0.45 ms
    instead of 8 of 0.6 plus a smaller setup; OSQP 75 ADMM iterations
    instead of 112 and no failure (2 before). 4 stages a block is the
    fastest tried (Clarabel: of 1, 2, 4, 5, 8; OSQP: of 1, 4, 8).

    Drake gives Clarabel a `LinearConstraint` row with equal bounds as two
    inequalities, so the gap and dynamics rows are one sparse
    `LinearEqualityConstraint` (before condensing that made its KKT matrix
    a third smaller, a step 17.9 -> 8.9 ms).

    For OSQP the variables are scaled by 1/sqrt of the condensed Hessian's
    diagonal (`SetVariableScaling`, which Drake's OSQP interface applies):
    with weights spanning six orders of magnitude that and an adaptive
    step size updated every 25 iterations halve the ADMM iterations. Drake
    sets up a new OSQP workspace every solve and takes no dual warm start;
    folding the shifted multipliers of the equalities into the linear cost
    (which keeps the solution) does not help, since the input rows'
    multipliers still start from zero: with the exact equality multipliers
    a hard step of the overlapping start took 700 ADMM iterations instead
    of 1175. So ADMM is stopped early (eps 1e-4 from rho 0.01) and the
    solution polished on the active set it found."""

    #: OSQP settings (Drake's names): see the class docstring.
    OSQP_OPTIONS = {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 20000,
                    "polishing": 1, "rho": 0.01, "adaptive_rho_interval": 25}
    #: Iterative refinement costs a third of Clarabel's time here; without
    #: it the recorded steps stay within 1e-7 of the exact solutions. Steps
    #: of 0.9999 of the way to the boundary (0.99 by default) save about
    #: one interior-point iteration in 13 (0.999) and 6 % more (0.9999).
    #: One pass of Clarabel's Ruiz equilibration instead of 10 (its
    #: default): 8 iterations instead of 11 on the recorded uav-uav steps,
    #: as close to the exact solutions (none: 6, but 2e-7 off at the
    #: median). Looser tolerances (1e-7) save 5 % and move the worst step's
    #: command three times as far.
    CLARABEL_OPTIONS = {"iterative_refinement_enable": False,
                        "max_step_fraction": 0.9999,
                        "equilibrate_max_iter": 1}
    #: Stages condensed into one block (see the class docstring).
    STAGES_PER_BLOCK = 4

    def __init__(self, qp, solver="drake-osqp", options=None,
                 stages_per_block=STAGES_PER_BLOCK):
        if solver not in ("drake-osqp", "clarabel"):
            raise ValueError(f"solver must be 'drake-osqp' or 'clarabel', "
                             f"got {solver!r}")
        _check_stages_per_block(stages_per_block)
        self.qp = qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        self._n_eq = n_eq = (N + 1) * nx  # rows and columns of the states
        self._map_dynamics(qp.A_layout.csc())
        self._map_hessian(qp.P_layout.csc())
        # Blocks of M stages (the last one may be shorter), in groups of
        # equal length, each group condensed at once.
        M = min(stages_per_block, N)
        starts = np.arange(0, N, M)
        self._groups = [(np.arange(N // M), M)]
        if N % M:
            self._groups.append((np.array([N // M]), N % M))
        self.n_blocks = n_blocks = starts.size
        self._starts = starts
        # The program's unknowns: the blocks' first states, x_N, the inputs.
        self.kept = np.append(starts, N)  # stages whose state is kept
        self._u0 = u0 = (n_blocks + 1) * nx  # first input among them
        n_y = u0 + N * nu
        self.prog = MathematicalProgram()
        self.y = self.prog.NewContinuousVariables(n_y, "y")
        # Unknowns of each group's blocks (x_s, its inputs): (blocks, nv).
        self._group_vars = [
            np.concatenate([blocks[:, None] * nx + np.arange(nx),
                            u0 + (starts[blocks, None] * nu
                                  + np.arange(m * nu))], axis=1)
            for blocks, m in self._groups]
        self._terminal_vars = n_blocks * nx + np.arange(nx)
        index_sets = [index for group in self._group_vars for index in group]
        index_sets.append(self._terminal_vars)
        self.costs = [self.prog.AddQuadraticCost(
            np.eye(index.size), np.zeros(index.size), self.y[index],
            is_convex=True) for index in index_sets]
        self._cost_vars = index_sets
        self.linear = self.prog.AddLinearCost(np.zeros(n_y), 0.0, self.y)
        # Rows: x_0 = gap, then x_{s+M} - E_M [x_s, u..] = phi_M per block.
        rows = [np.arange(u0)]
        cols = [np.arange(u0)]
        for blocks, index in zip((b for b, _ in self._groups),
                                 self._group_vars):
            nv = index.shape[1]
            rows.append(np.repeat((blocks[:, None] + 1) * nx
                                  + np.arange(nx), nv, axis=1).ravel())
            cols.append(np.tile(index, (1, nx)).ravel())
        self._eq_structure = (np.concatenate(rows), np.concatenate(cols))
        self._E_end = [np.zeros((blocks.size, nx, index.shape[1]))
                       for (blocks, _), index in zip(self._groups,
                                                     self._group_vars)]
        self.equality = self.prog.AddLinearEqualityConstraint(
            self._equality_matrix(), np.zeros(u0), self.y)
        # The input rows act on the inputs alone: kept as they are.
        A = qp.A_layout.csc()
        if A[n_eq:, :n_eq].nnz:
            raise AssertionError("the QP's input rows involve states")
        self.inputs = self.prog.AddLinearConstraint(
            A[n_eq:, n_eq:], qp.lower[n_eq:], qp.upper[n_eq:], self.y[u0:])
        self._written = None  # the QP's matrices condensed last
        self._condensed = None
        self.scale = np.ones(n_y)  # y = scale * (solver's variables)
        self._scaled = solver != "clarabel"
        self.solver = OsqpSolver() if self._scaled else ClarabelSolver()
        self.options = SolverOptions()
        defaults = self.OSQP_OPTIONS if self._scaled else self.CLARABEL_OPTIONS
        for name, value in dict(defaults, **(options or {})).items():
            self.options.SetOption(self.solver.solver_id(), name, value)

    def _map_dynamics(self, A):
        """Where the entries of -Ad_k and -Bd_k sit in the QP's A (CSC
        data): (positions, flat indices into (N, nx, nx) / (N, nx, nu))."""
        qp = self.qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        n_x = (N + 1) * nx
        rows = A.indices
        cols = np.repeat(np.arange(qp.n), np.diff(A.indptr))
        k, i = rows // nx - 1, rows % nx  # row of x_{k+1}'s dynamics
        dynamic = (rows >= nx) & (rows < n_x)
        state = dynamic & (cols < n_x) & (cols // nx == k)
        inputs = dynamic & (cols >= n_x)
        if np.any(inputs & ((cols - n_x) // nu != k)) or np.any(
                dynamic & (cols < n_x) & (cols // nx != k)
                & (cols != rows)):
            raise AssertionError("the QP's dynamics rows are not stagewise")
        self._Ad_map = (np.flatnonzero(state), np.ravel_multi_index(
            (k[state], i[state], cols[state] % nx), (N, nx, nx)))
        self._Bd_map = (np.flatnonzero(inputs), np.ravel_multi_index(
            (k[inputs], i[inputs], (cols[inputs] - n_x) % nu), (N, nx, nu)))

    def _map_hessian(self, upper):
        """(stage, row, column) in the stage blocks [x_k, u_k] of every
        entry of the Hessian's upper triangle (CSC data)."""
        qp = self.qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        n_x = (N + 1) * nx
        i = np.arange(qp.n)
        stage = np.where(i < n_x, i // nx, (i - n_x) // nu)
        position = np.where(i < n_x, i % nx, nx + (i - n_x) % nu)
        rows = upper.indices
        cols = np.repeat(np.arange(qp.n), np.diff(upper.indptr))
        if np.any(stage[rows] != stage[cols]):
            raise AssertionError("the QP Hessian couples two stages")
        self._hessian_map = (stage[rows], position[rows], position[cols])

    def _equality_matrix(self):
        values = np.concatenate([np.ones(self._u0)]
                                + [-E.ravel() for E in self._E_end])
        rows, cols = self._eq_structure
        return sparse.csc_matrix((values, (rows, cols)),
                                 shape=(self._u0, self.y.size))

    def _condense_matrices(self, P, A):
        """The blocks' E_i, S_i (stage i's [x; u] from the block's
        unknowns), S_i^T H_i and Hessians, from the QP's Hessian (upper
        triangle, CSC) and A; written into the program."""
        qp = self.qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        nz = nx + nu
        Ad = np.zeros(N * nx * nx)
        Bd = np.zeros(N * nx * nu)
        Ad[self._Ad_map[1]] = -A.data[self._Ad_map[0]]
        Bd[self._Bd_map[1]] = -A.data[self._Bd_map[0]]
        Ad, Bd = Ad.reshape(N, nx, nx), Bd.reshape(N, nx, nu)
        H = np.zeros((N + 1, nz, nz))
        k, r, c = self._hessian_map
        H[k, r, c] = P.data
        H[k, c, r] = P.data
        self._Ad = Ad
        self._condensed, Q_blocks = [], []
        for group, (blocks, M) in enumerate(self._groups):
            stages = self._starts[blocks, None] + np.arange(M)  # (b, M)
            nv = nx + M * nu
            E = np.zeros((blocks.size, M + 1, nx, nv))
            E[:, 0, :, :nx] = np.eye(nx)
            S = np.zeros((blocks.size, M, nz, nv))
            for i in range(M):
                S[:, i, :nx] = E[:, i]
                S[:, i, nx + np.arange(nu), nx + i * nu + np.arange(nu)] = 1.0
                E[:, i + 1] = Ad[stages[:, i]] @ E[:, i]
                E[:, i + 1, :, nx + i * nu:nx + (i + 1) * nu] += \
                    Bd[stages[:, i]]
            G = np.swapaxes(S, 2, 3) @ H[stages]  # S_i^T H_i
            Q = np.einsum("bivz,bizw->bvw", G, S)
            Q = 0.5 * (Q + np.swapaxes(Q, 1, 2))
            self._condensed.append((blocks, stages, E, S, G))
            self._E_end[group] = E[:, -1]
            Q_blocks.extend(Q)
        Q_blocks.append(H[N, :nx, :nx])
        for cost, Q in zip(self.costs, Q_blocks):
            cost.evaluator().UpdateCoefficients(Q, np.zeros(Q.shape[0]), 0.0,
                                                True)
        self.equality.evaluator().UpdateCoefficients(self._equality_matrix(),
                                                     np.zeros(self._u0))
        if self._scaled:
            d = np.zeros(self.y.size)
            for index, Q in zip(self._cost_vars, Q_blocks):
                d[index] = np.diag(Q)
            self.scale = 1.0 / np.sqrt(np.maximum(d, 1e-6 * d.max()))
            for variable, scale in zip(self.y, self.scale):
                self.prog.SetVariableScaling(variable, float(scale))

    def _offsets(self):
        """phi_i of every group, the condensed linear cost and the
        equalities' right-hand side, from the QP's vectors."""
        qp = self.qp
        nx, nu, N = qp.model.nx, qp.model.nu, qp.N
        n_x = (N + 1) * nx
        c = qp.lower[nx:n_x].reshape(N, nx)  # x_{k+1} = Ad x_k + Bd u_k + c
        g = np.concatenate([qp.q[:N * nx].reshape(N, nx),
                            qp.q[n_x:].reshape(N, nu)], axis=1)
        linear = np.zeros(self.y.size)
        rhs = np.empty(self._u0)
        rhs[:nx] = qp.lower[:nx]
        phis = []
        for (blocks, stages, E, S, G), index in zip(self._condensed,
                                                    self._group_vars):
            M = stages.shape[1]
            phi = np.zeros((stages.shape[0], M + 1, nx))
            for i in range(M):
                phi[:, i + 1] = np.einsum("bij,bj->bi", self._Ad[stages[:, i]],
                                          phi[:, i]) + c[stages[:, i]]
            linear[index] = np.einsum("bivx,bix->bv", G[..., :nx],
                                      phi[:, :M]) + \
                np.einsum("bizv,biz->bv", S, g[stages])
            rhs[(blocks[:, None] + 1) * nx + np.arange(nx)] = \
                phi[:, -1]
            phis.append(phi)
        linear[self._terminal_vars] = qp.q[N * nx:n_x]
        return phis, linear, rhs

    def _expand(self, y, phis):
        """The QP's deviations dz from the program's unknowns y."""
        qp = self.qp
        nx, N = qp.model.nx, qp.N
        X = np.empty((N + 1, nx))
        X[self.kept] = y[:self._u0].reshape(-1, nx)
        for (_, stages, E, _, _), phi, index in zip(
                self._condensed, phis, self._group_vars):
            X[stages[:, 1:]] = np.einsum("bivw,bw->biv", E[:, 1:-1],
                                         y[index]) + phi[:, 1:-1]
        return np.concatenate([X.ravel(), y[self._u0:]])

    def solve(self, z_guess, y_guess, warm=None):
        qp = self.qp
        n_eq, nx = self._n_eq, qp.model.nx
        try:
            P, A = qp.P_layout.csc(), qp.A_layout.csc()
            if self._written is None or not (
                    np.array_equal(P.data, self._written[0])
                    and np.array_equal(A.data, self._written[1])):
                # Forgotten first: a failed write leaves no stale match.
                self._written = None
                self._condense_matrices(P, A)
                self._written = (P.data.copy(), A.data.copy())
            phis, linear, rhs = self._offsets()
            self.linear.evaluator().UpdateCoefficients(linear, 0.0)
            self.equality.evaluator().set_bounds(rhs, rhs)
            self.inputs.evaluator().set_bounds(qp.lower[n_eq:],
                                               qp.upper[n_eq:])
            # In the program's own unknowns (Drake applies the scaling; its
            # OSQP starts cold whatever the guess, Clarabel takes none).
            dz = z_guess - qp.z_bar
            guess = np.concatenate([dz[:n_eq].reshape(-1, nx)[self.kept]
                                    .ravel(), dz[n_eq:]])
            result = self.solver.Solve(self.prog, guess, self.options)
        except RuntimeError as error:  # Drake rejects the data or fails
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                                f"{error}") from error
        y = result.get_x_val()  # the program's only variables, unscaled
        z = qp.z_bar + self._expand(y, phis)
        details = result.get_solver_details()
        iterations = details.iter if self._scaled else details.iterations
        return SolveResult(z=z, y=None, success=result.is_success(),
                           iterations=int(iterations),
                           status=str(result.get_solution_result()))


def _check_stages_per_block(value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"stages_per_block must be a positive integer, "
                         f"got {value!r}")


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

    Why this formulation (full multiple shooting): measured against it on
    recorded uav-uav steps (solve CPU, same converged solutions), shooting
    nodes only every M stages with the states between rolled out (the
    QP backends' condensing, exact RK4 inside a block) shrinks IPOPT's
    KKT matrix but its limited-memory Hessian then needs 16 iterations
    instead of 6 (M = 4: 250 ms against 168); with the variables of each
    block also whitened by the Cholesky factor of its Gauss-Newton
    Hessian at the guess, 5 iterations, but each SPRAL factorisation of
    the denser matrix costs 11 ms instead of 7 (M = 2, 3, 4: 160-200 ms;
    8 and more: 340 ms and up, Drake's AutoDiff conversions growing with
    the square of a block's variables). SNOPT gains from that form (133
    against 173 ms at a tolerance that leaves the same distance to
    IPOPT's solutions, its major optimality 1e-7), not enough to carry a
    second formulation. Drake's IPOPT evaluates every Python cost and
    constraint through AutoDiff (no double-gradient path) and factorises
    with SPRAL only, whose factorisations stay near 7 ms for these
    matrices; `mu_strategy` monotone (Drake's default is adaptive) makes
    no difference.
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
        _check_stages_per_block(stages_per_block)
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
        # Imported here: the module imports the models, which import this.
        from bearing_formation.systems.mpc.single_shooting import (
            SingleShootingBackend,
        )
        return SingleShootingBackend(qp, solver)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; "
                     f"got {solver!r}")


def converged_sqp(qp, x0, X, U, params, reference, max_iterations=50,
                  tolerance=1e-9):
    """The minimiser of the MPC's nonlinear program near the plan (X (N+1,
    nx), U (N, nu)): the Gauss-Newton SQP, each QP linearised about the
    last plan (Jacobians refreshed) and solved exactly by a cold Riccati
    backend, iterated until no entry of the plan moves by more than
    ``tolerance`` (1 + |entry|). The reference the NLP backends and the
    real-time iteration are checked against. X[0] is replaced by ``x0``.

    Returns (X, U, iterations). Raises ValueError for an x0 or a plan of
    the wrong shape or not finite, a max_iterations that is no positive
    integer or a tolerance that is not positive; SolverFailure when a QP
    has no solution or the plan still moves after ``max_iterations``.
    Leaves ``qp`` linearised about the result (a follower's next step
    reloads its own Jacobians)."""
    if isinstance(max_iterations, bool) or not isinstance(
            max_iterations, (int, np.integer)) or max_iterations < 1:
        raise ValueError(f"max_iterations must be a positive integer, got "
                         f"{max_iterations!r}")
    if not tolerance > 0:
        raise ValueError(f"tolerance must be positive, got {tolerance!r}")
    nx, nu, N = qp.model.nx, qp.model.nu, qp.N
    x0 = np.array(x0, dtype=float)
    X, U = np.array(X, dtype=float), np.array(U, dtype=float)
    if x0.shape != (nx,) or X.shape != (N + 1, nx) or U.shape != (N, nu):
        raise ValueError(f"x0 must be ({nx},) and the plan X ({N + 1}, {nx})"
                         f" and U ({N}, {nu}), got {x0.shape}, {X.shape} "
                         f"and {U.shape}")
    for name, value in (("x0", x0), ("X", X), ("U", U)):
        bad = np.argwhere(~np.isfinite(value))
        if bad.size:
            index = tuple(int(i) for i in bad[0])
            raise ValueError(f"{name} must be finite, got "
                             f"{float(value[index])} at {name}{list(index)}")
    backend = make_backend(qp, "riccati")
    X[0] = x0
    for iteration in range(1, max_iterations + 1):
        qp.linearize(x0, X, U, params, reference)
        z = qp.stack(X, U)
        result = backend.solve(z, None)
        if not result.success:
            raise SolverFailure(f"SQP iteration {iteration}: the QP has no "
                                f"solution ({result.status})")
        moved = np.max(np.abs(result.z - z) / (1.0 + np.abs(z)))
        X, U = (part.copy() for part in qp.split(result.z))
        if moved <= tolerance:
            return X, U, iteration
    raise SolverFailure(f"the SQP still moves the plan by {moved:.1e} "
                        f"(relative) after {max_iterations} iterations")
