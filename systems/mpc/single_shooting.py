"""The follower OCP in single-shooting form for Drake's NLP solvers.

The states are eliminated through the exact RK4 rollout from x_0, so the
unknowns are the N x nu inputs alone::

    min_U  sum_k 1/2 ||r_k(x_k, u_k)||^2_W + 1/2 ||r_N(x_N)||^2_WN
    s.t.   lc <= C u_k <= uc,   x_0 = x_hat, x_{k+1} = RK4(x_k, u_k),

the same optimum as the multiple-shooting program of `NlpBackend`. Cost
and gradient come in doubles from compiled code: the rollout with its
sensitivities (the model's RK4 kernel chained over the stages in one
call) and the adjoint sweep (`kernels.adjoint_sweep`), handed to Drake
in doubles as the point's first-order model in C++ costs (see
`SingleShootingBackend`).
"""

import numpy as np
import scipy.sparse as sparse
from numba import njit
from pydrake.solvers import (
    IpoptSolver,
    L1NormCost,
    MathematicalProgram,
    SnoptSolver,
    SolverOptions,
)

from bearing_formation.systems.mpc import quadrotor_follower, unicycle_follower
from bearing_formation.systems.mpc.kernels import adjoint_sweep
from bearing_formation.systems.mpc.result import SolveResult, SolverFailure
from bearing_formation.systems.mpc.riccati import RiccatiBackend


#: Models with a compiled rollout (`_rollout`'s ``kind``).
_QUADROTOR, _UNICYCLE = 0, 1


@njit(cache=True)
def _rollout(kind, x0, U, leader_velocity, distance, constants, h,
             jacobians):
    """X (N+1, nx) from x0 and the inputs U, with Ad, Bd (N, ...; no stages
    without ``jacobians``): the model's compiled RK4 (`_rk4`, its
    sensitivities generated) chained over the stages in one call."""
    N, nx = U.shape[0], x0.size
    X = np.empty((N + 1, nx))
    X[0] = x0
    if kind == _QUADROTOR:
        x_next, Ad, Bd = quadrotor_follower._rk4(
            X[:1], U, leader_velocity, distance, constants, h, jacobians,
            True)
    else:
        x_next, Ad, Bd = unicycle_follower._rk4(
            X[:1], U, leader_velocity, distance, h, jacobians, True)
    X[1:] = x_next
    return X, Ad, Bd


def rollout_function(model):
    """rollout(x0, U, params, h, jacobians) -> (X (N+1, nx), Ad, Bd) for a
    prediction model: compiled for the follower models (a wrapper such as
    `ClearanceModel` passes its model's ``rk4`` through), else one
    ``model.rk4`` call a stage."""
    base = getattr(model.rk4, "__self__", model)

    def arrays(x0, U, params):
        return (np.ascontiguousarray(x0, dtype=float),
                np.ascontiguousarray(U, dtype=float),
                np.ascontiguousarray(params["leader_velocity"], dtype=float),
                np.ascontiguousarray(params["distance"][:, 0], dtype=float))

    kinds = ((quadrotor_follower.QuadrotorFollowerModel, _QUADROTOR),
             (unicycle_follower.UnicycleFollowerModel, _UNICYCLE))
    kind = next((k for cls, k in kinds if isinstance(base, cls)), None)
    if kind is not None:
        constants = base._constants if kind == _QUADROTOR else np.zeros(0)

        def rollout(x0, U, params, h, jacobians):
            return _rollout(kind, *arrays(x0, U, params), constants, h,
                            jacobians)
        return rollout

    def rollout(x0, U, params, h, jacobians):
        N, nx = U.shape[0], np.size(x0)
        X = np.empty((N + 1, nx))
        X[0] = x0
        Ad, Bd = [], []
        for k in range(N):
            p = {key: (v[k:k + 1] if v.shape[0] > 1 else v)
                 for key, v in params.items()}
            x_next, A, B = model.rk4(X[k:k + 1], U[k:k + 1], p, h, jacobians)
            X[k + 1] = x_next[0]
            Ad.append(A)
            Bd.append(B)
        return (X, np.concatenate(Ad), np.concatenate(Bd)) if jacobians \
            else (X, None, None)
    return rollout


def stage_hessian_blocks(Ad, Bd, Jx, Ju, W, JN, WN):
    """The diagonal blocks H_kk (N, nu, nu) of the single-shooting
    Gauss-Newton Hessian in the inputs: Ju_k^T W Ju_k + Bd_k^T P_{k+1}
    Bd_k, P the states' cost-to-go, P_N = JN^T WN JN, P_k = Jx_k^T W Jx_k
    + Ad_k^T P_{k+1} Ad_k (u_k moves x_{k+1} onwards only)."""
    N = Bd.shape[0]
    Q = np.einsum("kri,r,krj->kij", Jx, W, Jx)
    H = np.einsum("kri,r,krj->kij", Ju, W, Ju)
    P = JN.T @ (WN[:, None] * JN)
    for k in range(N - 1, -1, -1):
        H[k] += Bd[k].T @ P @ Bd[k]
        P = Q[k] + Ad[k].T @ P @ Ad[k]
    return H


def _input_box(C, lower, upper):
    """(lower, upper) (nu,) on the inputs from rows of C with one nonzero
    each (c u_j in [l, u]), intersected; infinite where no row bounds."""
    box = np.full((2, C.shape[1]), np.inf)
    box[0] = -np.inf
    for row, l, u in zip(C, lower, upper):
        j = np.flatnonzero(row)[0]
        lo, hi = sorted((l / row[j], u / row[j]))
        box[0, j], box[1, j] = max(box[0, j], lo), min(box[1, j], hi)
    return box[0], box[1]


class SingleShootingBackend:
    """The follower OCP in single-shooting form (module docstring) as one
    `MathematicalProgram` built once, solved to convergence every step by
    IPOPT or SNOPT, warm-started from the shifted plan's inputs.

    The unknowns are scaled deviations v of the inputs from that plan,
    u_k = u_ref,k + D_k v_k, D_k diagonal, so that the quasi-Newton
    Hessians start near the cost's curvature: ``scaling`` "inputs" (IPOPT's
    default) 1/sqrt of the diagonal of the inputs' own weights (Ju^T W
    Ju): the Hessian in v is then the identity plus the states' part, of
    low rank (on recorded uav-uav steps its eigenvalues are 1 to 316, 18
    of them above 1.5); "diagonal" (SNOPT's) 1/sqrt of the diagonal of the
    Gauss-Newton Hessian H_kk (`stage_hessian_blocks`; eigenvalues 0.1 to
    45); "none". Whitening each stage's block did not reduce the
    iterations. Whitening the 20 largest eigen-directions of the whole
    Hessian as well (U - U_ref = D (I + V M V^T) v, w = V^T v extra
    unknowns so that the rows stay sparse but for r dense columns) did on
    the run's hard second half (IPOPT 11 evaluations instead of 34, SNOPT
    13 instead of 95; none on the first steps), but the dense columns and
    rows made each SPRAL factorisation 5 ms and each SNOPT iteration 5 ms:
    290 and 160 ms a step. Rows of the input constraint on one input
    are bounds on v, the others one sparse linear constraint (C D_k per
    stage); as bounds through the rotor rows' inverse the Hessian in v
    was so badly conditioned that IPOPT took 104 iterations instead of 17.

    The rows a solver is handed (``rows_within``): each general row
    (the rotor limits, one per rotor and stage) costs IPOPT a slack, a
    multiplier and more work in every back-solve of its KKT matrix, yet
    most of them are far from their limits. So only the rows within
    ``rows_within`` of their range from a limit at the start are handed
    over; if the solution breaks another row (by more than 1e-8 of its
    range), the program is solved again from that solution with the rows
    it broke or came that near added, and a third time with all of them.
    A solution of the screened program that keeps every row is a solution
    of the whole one (the dropped rows' multipliers are zero), so
    screening changes the time, not the answer.
    ``rows_handed`` and ``row_solves`` tell what the last solve did.

    The start (``start``): "qp" (the default) is the solution of the
    step's QP (`RiccatiBackend`, cold: the real-time iteration's one
    Gauss-Newton step from the shifted plan), the shifted plan itself
    when that QP has no solution; "plan" the shifted plan. A model whose
    input constraint the Riccati backend cannot take (its matrix not of
    full column rank) starts from the plan (``start`` then reads "plan").
    On 21 recorded uav-uav steps the QP's start cut IPOPT's evaluations
    from 34 to 30 and SNOPT's from 88 to 54 at the median
    (`examples/compare_nlp_starts.py`; README, "Performance").

    The cost reaches the solver in doubles. Drake's IPOPT and SNOPT
    evaluate costs on AutoDiff inputs only (the identity over the
    variables), and a Python cost turns that 320 x 320 identity into 320
    Python objects at every evaluation (0.5 ms of the 0.8 ms an evaluation
    took). Both solvers call the program's visualization callbacks with
    the point, in doubles, just before they evaluate its costs
    (`ipopt_solver_internal.cc` EvaluateCosts, `snopt_solver.cc`
    snopt_userfun). So the callback computes cost and gradient there and
    writes them into C++ costs as the first-order model at that point,
    f(v_bar) + g^T (v - v_bar), which the solver then evaluates at v_bar:
    the value is the cost and its gradient the gradient. The model is a
    sum of m costs, one per block of ``COST_BLOCK`` unknowns v_j (m =
    ceil(n / ``COST_BLOCK``)), each a_j^T v_j + b_j with b_j chosen so
    that it equals f(v_bar) / m at v_bar: the solvers evaluate each cost
    on AutoDiff seeded with the identity over its own unknowns, so one
    cost on all 320 costs 320 derivative vectors of 320 entries an
    evaluation, ten of 32 a tenth of that (on 21 recorded uav-uav steps
    5 % of a step for both solvers). IPOPT's blocks are each a `LinearCost`.
    SNOPT moves linear costs into its constant objective row, read once,
    so its blocks are each a one-row `L1NormCost` |a_j^T v_j + b_j|: the
    cost, a weighted sum of squares, is never negative, so at v_bar each
    is its linear model itself (a `QuadraticCost` with a zero Hessian
    would copy 320 x 320 zeros at every update, 0.2 ms). After the
    solve the model's point must be the solution's (it is the last
    point evaluated) and its value the cost there, else `SolverFailure`:
    a solver that evaluated its costs without the callback would be
    caught. Failures (the solver's or Drake's) raise `SolverFailure`; the
    iterations reported are the cost's evaluations.
    """

    #: Options a solver gets unless ``options`` say otherwise (measured on
    #: recorded uav-uav steps, see the README). IPOPT: SPRAL as in
    #: `NlpBackend`; the problem scaled already (IPOPT's gradient scaling
    #: would make the scaled Hessian about 1/100 of the identity); 20 pairs
    #: in the limited-memory Hessian (6 by default: 65 evaluations instead
    #: of 24 at the median); the start, the shifted plan, pushed 1e-6 into
    #: the bounds instead of 1e-2 (17.5 evaluations instead of 20 on the
    #: first steps); tol 1e-5: from the step's QP solution the inputs end
    #: within 1.1e-6 (relative) of the converged SQP on 21 recorded
    #: uav-uav steps, closer than SNOPT's 6.4e-6, in 23 evaluations at the
    #: median instead of 30 for 1e-7 (8e-8 off): the last two digits of
    #: the gradient are the limited-memory Hessian's slowest part. SNOPT:
    #: the linear rows feasible to 1e-9 (at 1e-6, after SNOPT's own
    #: scaling, the rotor limits were violated by 2e-5 and the inputs 1e-2
    #: from the optimum), optimality 1e-8; for programs of more than
    #: ``SNOPT_DENSE_UNKNOWNS`` unknowns, ``SNOPT_CG_OPTIONS`` as well.
    DEFAULT_OPTIONS = {
        "ipopt": {"print_level": 0, "spral_scaling": "none",
                  "spral_nemin": 2, "nlp_scaling_method": "none",
                  "limited_memory_max_history": 20, "tol": 1e-5,
                  "bound_push": 1e-6, "bound_frac": 1e-6,
                  "slack_bound_push": 1e-6, "slack_bound_frac": 1e-6},
        "snopt": {"Minor feasibility tolerance": 1e-9,
                  "Major optimality tolerance": 1e-8}}
    #: SNOPT's QP subproblems beyond 50 superbasics by conjugate gradients,
    #: to a relative residual of 0.1 instead of 0.01, for programs of more
    #: than ``SNOPT_DENSE_UNKNOWNS`` unknowns. All unknowns are superbasic,
    #: and SNOPT keeps a dense factor of the reduced Hessian, rebuilt from
    #: the limited-memory one at every major iteration: for the quadrotor's
    #: 320 unknowns that took most of a step (`formation run uav-uav
    #: --mpc-solver snopt` 76-79 -> 47-54 ms, the same evaluations; the
    #: residual 0.1 made the slowest of 21 recorded steps 5-15 % faster,
    #: the inputs as close to the converged SQP). For the unicycle's 160
    #: the dense factor is cheaper and the conjugate gradients slow (its
    #: turn rate has no weight of its own): on 41 recorded ugv-ugv steps
    #: median 22 ms dense, 40 ms with these options (p95 79 and 296 ms).
    #: The count of unknowns stands in for the model: the thesis' horizon
    #: (80 stages) gives the quadrotor 320, the unicycle 160. To keep the
    #: dense factor on a larger program pass ``options`` {"Reduced Hessian
    #: dimension": 2000, "CG tolerance": 0.01} (SNOPT's own defaults).
    SNOPT_CG_OPTIONS = {"Reduced Hessian dimension": 50, "CG tolerance": 0.1}
    SNOPT_DENSE_UNKNOWNS = 200
    #: The general input rows each solver is handed (``rows_within``, see
    #: the class docstring; None: all of them): those within 0.2 of their
    #: range from a limit at the start. On 21 recorded uav-uav steps: IPOPT
    #: median 58.7 -> 50.5 ms, SNOPT 90.2 -> 77.7 ms; the two steps that
    #: need a second solve take 1.6-1.9 times as long as with all rows.
    DEFAULT_ROWS_WITHIN = {"ipopt": 0.2, "snopt": 0.2}
    #: The unknowns per block of the cost's model (class docstring).
    COST_BLOCK = 32
    #: The scaling D each solver starts from (see the class docstring).
    DEFAULT_SCALING = {"ipopt": "inputs", "snopt": "diagonal"}
    SCALINGS = ("diagonal", "inputs", "none")
    STARTS = ("qp", "plan")

    def __init__(self, qp, solver="ipopt", scaling=None, options=None,
                 start="qp", rows_within="default"):
        if solver not in ("ipopt", "snopt"):
            raise ValueError(f"solver must be 'ipopt' or 'snopt', got "
                             f"{solver!r}")
        if isinstance(rows_within, str) and rows_within == "default":
            rows_within = self.DEFAULT_ROWS_WITHIN[solver]
        if rows_within is not None and (
                isinstance(rows_within, bool)
                or not isinstance(rows_within, (int, float))
                or not np.isfinite(rows_within) or rows_within < 0):
            raise ValueError(f"rows_within must be None or a finite "
                             f"fraction >= 0, got {rows_within!r}")
        self.rows_within = rows_within
        if start not in self.STARTS:
            raise ValueError(f"start must be one of {', '.join(self.STARTS)}"
                             f"; got {start!r}")
        if scaling is None and solver in self.DEFAULT_SCALING:
            scaling = self.DEFAULT_SCALING[solver]
        if scaling not in self.SCALINGS:
            raise ValueError(f"scaling must be one of "
                             f"{', '.join(self.SCALINGS)}; got {scaling!r}")
        self.qp, self.scaling, self.start = qp, scaling, start
        self._qp_backend = None
        if start == "qp":
            try:
                self._qp_backend = RiccatiBackend(qp)
            except ValueError:  # no Riccati form of its limits
                self.start = "plan"
        model, N, nu = qp.model, qp.N, qp.model.nu
        self._rollout = rollout_function(model)
        self.x0 = self.params = self.reference = None
        self.U_ref = np.zeros((N, nu))
        C = np.asarray(model.input_matrix, dtype=float)
        lower = np.asarray(model.input_lower, dtype=float)
        upper = np.asarray(model.input_upper, dtype=float)
        # Rows on one input are bounds (IPOPT keeps them out of its KKT
        # matrix); the others general rows.
        single = np.count_nonzero(C, axis=1) == 1
        self._box = _input_box(C[single], lower[single], upper[single])
        self._C = C[~single]
        self._bounds = (np.tile(lower[~single], N),
                        np.tile(upper[~single], N))
        # A row's distance to its limits is measured in its range (in the
        # finite limit's size when one side is open).
        span = self._bounds[1] - self._bounds[0]
        finite = np.where(np.isfinite(self._bounds), np.abs(self._bounds),
                          0.0).max(axis=0)
        self._row_scale = np.where(np.isfinite(span), span,
                                   np.maximum(finite, 1.0))
        self.rows_handed = 0
        self.row_solves = 0
        self.D = np.ones((N, nu))
        self._pattern = None
        self.evaluations = 0
        self.prog = MathematicalProgram()
        self.v = self.prog.NewContinuousVariables(N * nu, "v")
        self.box = self.prog.AddBoundingBoxConstraint(
            np.full(N * nu, -np.inf), np.full(N * nu, np.inf), self.v)
        self.inputs = None  # the rows handed over, set by each solve
        n = self.v.size
        self._snopt = solver == "snopt"
        # The cost's model in blocks of unknowns (class docstring).
        self._blocks = [slice(i, min(i + self.COST_BLOCK, n))
                        for i in range(0, n, self.COST_BLOCK)]
        if self._snopt:
            self.costs = [self.prog.AddCost(
                L1NormCost(np.zeros((1, b.stop - b.start)), np.ones(1)),
                self.v[b]) for b in self._blocks]
        else:
            self.costs = [self.prog.AddLinearCost(
                np.zeros(b.stop - b.start), 0.0, self.v[b])
                for b in self._blocks]
        # The model's coefficients, written into these arrays and handed
        # to the costs through views of them (a pybind11 call a block).
        self._evaluators = [cost.evaluator() for cost in self.costs]
        self._block_starts = np.array([b.start for b in self._blocks],
                                      dtype=np.intp)
        self._a = np.empty((1, n))
        self._a_blocks = [self._a[:, b] if self._snopt else self._a[0, b]
                          for b in self._blocks]
        self._b = np.empty(len(self._blocks))
        self._b_blocks = [self._b[j:j + 1] for j in range(self._b.size)]
        self._model_point = np.full(n, np.nan)
        self.prog.AddVisualizationCallback(self.model_cost_at, self.v)
        self.solver = SnoptSolver() if self._snopt else IpoptSolver()
        self.options = SolverOptions()
        defaults = dict(self.DEFAULT_OPTIONS[solver])
        if self._snopt and n > self.SNOPT_DENSE_UNKNOWNS:
            defaults.update(self.SNOPT_CG_OPTIONS)
        for name, value in dict(defaults, **(options or {})).items():
            self.options.SetOption(self.solver.solver_id(), name, value)

    def _input_matrix(self):
        """C D_k per stage, block diagonal (CSC; its pattern fixed, the
        values rescaled)."""
        if self._pattern is None:
            self._pattern = sparse.block_diag([self._C] * self.qp.N,
                                              format="csc")
            self._columns = np.repeat(np.arange(self._pattern.shape[1]),
                                      np.diff(self._pattern.indptr))
        matrix = self._pattern.copy()
        matrix.data *= self.D.ravel()[self._columns]
        return matrix

    def inputs_of(self, v):
        return self.U_ref + np.reshape(v, self.D.shape) * self.D

    def evaluate(self, U, gradient=True):
        """(cost, dcost/dU (N, nu) or None, X) of the inputs U."""
        qp, model = self.qp, self.qp.model
        X, Ad, Bd = self._rollout(self.x0, U, self.params, qp.h, gradient)
        r, Jx, Ju = model.stage_residuals(X[:-1], U, self.reference,
                                          gradient)
        rN, JN = model.terminal_residuals(X[-1], self.reference)
        Wr, WrN = qp.W * r, qp.WN * rN
        cost = 0.5 * (np.sum(r * Wr) + rN @ WrN)
        if not gradient:
            return cost, None, X
        lin_x = np.empty((qp.N + 1, model.nx))
        lin_x[:-1] = np.einsum("kr,krn->kn", Wr, Jx)
        lin_x[-1] = JN.T @ WrN
        lin_u = np.einsum("kr,krn->kn", Wr, Ju)
        return cost, adjoint_sweep(Ad, Bd, lin_x, lin_u), X

    def model_cost_at(self, v):
        """Writes the cost's first-order model at the scaled inputs v into
        the program's cost (class docstring): its value there the cost, its
        gradient the gradient."""
        v = np.array(v, dtype=float)
        if np.array_equal(v, self._model_point):
            return  # IPOPT asks again for a point it has (a third of calls)
        self.evaluations += 1
        cost, grad, _ = self.evaluate(self.inputs_of(v))
        a = self._a[0]
        np.multiply(grad.ravel(), self.D.ravel(), out=a)
        # Each block's model takes an equal share of the cost as its value
        # at v (positive, so that SNOPT's |.| is the model itself there).
        np.subtract(cost / self._b.size,
                    np.add.reduceat(a * v, self._block_starts), out=self._b)
        # SNOPT's L1NormCost takes b as a vector, IPOPT's LinearCost a float.
        b_blocks = self._b_blocks if self._snopt else self._b.tolist()
        for evaluator, a_block, b_block in zip(self._evaluators,
                                               self._a_blocks, b_blocks):
            evaluator.UpdateCoefficients(a_block, b_block)
        self._model_point = v

    def _scale(self, U):
        """D at the inputs U (see the class docstring)."""
        qp, model = self.qp, self.qp.model
        if self.scaling == "none":
            return np.ones((qp.N, model.nu))
        X, Ad, Bd = self._rollout(self.x0, U, self.params, qp.h, True)
        _, Jx, Ju = model.stage_residuals(X[:-1], U, self.reference)
        _, JN = model.terminal_residuals(X[-1], self.reference)
        if self.scaling == "inputs":
            d = np.einsum("kri,r,kri->ki", Ju, qp.W, Ju)
        else:
            H = stage_hessian_blocks(Ad, Bd, Jx, Ju, qp.W, JN, qp.WN)
            d = np.einsum("kii->ki", H)
        return 1.0 / np.sqrt(np.maximum(d, 1e-6 * max(d.max(), 1.0)))

    def start_point(self, z_guess):
        """The stacked plan the NLP starts from (``start``): the solution
        of the QP as the step linearised it, or `z_guess` (the shifted
        plan) when that QP has none or was linearised elsewhere (its
        plan, all but the initial state, not `z_guess`'s: a caller that
        did not linearise about `z_guess` starts from it)."""
        nx = self.qp.model.nx
        if self._qp_backend is None or not np.array_equal(
                self.qp.z_bar[nx:], np.asarray(z_guess)[nx:]):
            return z_guess
        result = self._qp_backend.solve(z_guess, None)
        if not result.success or not np.all(np.isfinite(result.z)):
            return z_guess
        return result.z

    def _hand_rows(self, keep, applied):
        """The general input rows `keep` (bool per row) as the program's
        one linear constraint on v (none when no row is kept)."""
        if self.inputs is not None:
            self.prog.RemoveConstraint(self.inputs)
            self.inputs = None
        self.rows_handed = int(np.count_nonzero(keep))
        if self.rows_handed:
            lower, upper = self._bounds
            self.inputs = self.prog.AddLinearConstraint(
                self._input_matrix().tocsr()[keep].tocsc(),
                (lower - applied)[keep], (upper - applied)[keep], self.v)

    def _near_limits(self, rows):
        """Which general rows' values `rows` lie within ``rows_within`` of
        their range from a limit."""
        lower, upper = self._bounds
        return np.minimum(rows - lower, upper - rows) < \
            self.rows_within * self._row_scale

    def _solve_with_rows(self):
        """Solves with the general input rows screened (class docstring):
        those within ``rows_within`` of a limit at the start, then also the
        ones the solution broke or came near, then all."""
        lower, upper = self._bounds
        applied = (self.U_ref @ self._C.T).ravel()
        keep = np.ones(applied.size, dtype=bool) if self.rows_within is None \
            else self._near_limits(applied)
        self.row_solves = 0
        start = np.zeros(self.v.size)
        while True:
            self._hand_rows(keep, applied)
            result = self.solver.Solve(self.prog, start, self.options)
            self.row_solves += 1
            if keep.all():
                return result
            v = result.GetSolution(self.v)
            rows = (self.inputs_of(v) @ self._C.T).ravel()
            # Beyond the solvers' own tolerance on the rows they were handed.
            slack = 1e-8 * self._row_scale
            broken = ~keep & ((rows < lower - slack) | (rows > upper + slack))
            if not broken.any() and result.is_success():
                return result
            # Then the rows near their limits at this solution as well.
            keep = keep | broken | self._near_limits(rows) \
                if self.row_solves == 1 else np.ones_like(keep)
            # Again from this solution: it is the answer but for the rows
            # it broke.
            if np.all(np.isfinite(v)):
                start = v

    def solve(self, z_guess, y_guess, x0, params, reference):
        qp = self.qp
        z_guess = self.start_point(z_guess)
        self.x0 = np.asarray(x0, dtype=float)
        self.params, self.reference = params, reference
        self.evaluations = 0
        try:
            self.U_ref = qp.split(np.asarray(z_guess, dtype=float))[1].copy()
            self.D = self._scale(self.U_ref)
            self._model_point = np.full(self.v.size, np.nan)  # new problem
            self.box.evaluator().set_bounds(
                ((self._box[0] - self.U_ref) / self.D).ravel(),
                ((self._box[1] - self.U_ref) / self.D).ravel())
            result = self._solve_with_rows()
            v = result.GetSolution(self.v)
            U = self.inputs_of(v)
            cost, _, X = self.evaluate(U, False)
        except (RuntimeError, np.linalg.LinAlgError) as error:
            raise SolverFailure(f"{self.solver.solver_id().name()}: "
                                f"{error}") from error
        name = self.solver.solver_id().name()
        if not np.isfinite(cost):  # SNOPT reports success on a NaN cost
            raise SolverFailure(f"{name}: non-finite cost {cost}")
        reported = result.get_optimal_cost()
        if not np.array_equal(v, self._model_point) or not np.isclose(
                reported, cost, rtol=1e-9, atol=0.0):
            raise SolverFailure(
                f"{name}: the cost model was not evaluated at the solution "
                f"(reported cost {reported}, the cost there {cost})")
        return SolveResult(z=qp.stack(X, U), y=None,
                           success=result.is_success(),
                           iterations=self.evaluations,
                           status=str(result.get_solution_result()))
