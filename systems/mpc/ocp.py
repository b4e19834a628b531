"""The optimal control problem shared by every follower MPC.

Multiple shooting over N intervals of length h with an RK4 integrator and a
least-squares cost (MATMPC's formulation, Eq. 5.1)::

    min  sum_k 1/2 ||r_k(x_k, u_k)||^2_W + 1/2 ||r_N(x_N)||^2_WN
    s.t. x_0 = x_hat,  x_{k+1} = RK4(x_k, u_k),  lc <= C u_k <= uc

solved by Gauss-Newton SQP with one QP per control step (real-time
iteration): dynamics and residuals are linearised about the previous plan
shifted by one interval. The QP's unknowns are the deviations from that
plan (z = z_bar + dz), so its gradient is the cost gradient at the plan,
small near convergence; in absolute unknowns the linear term carries
H z_bar, which with weights of 1e5 inflates OSQP's relative tolerances. The QP's sparsity is fixed once; every step only
rewrites values (vectorised over the horizon, no Python loop over stages).

A prediction model provides, for stacked stages (arrays of shape (M, ...)):
``nx, nu, nr, nr_terminal``; structural masks ``A_pattern (nx, nx)``,
``B_pattern (nx, nu)``, ``residual_x_pattern (nr, nx)``,
``residual_u_pattern (nr, nu)``, ``terminal_x_pattern (nr_terminal, nx)``;
``dynamics(x, u, p)``; ``dynamics_jacobians(x, u, p) -> (A, B)``;
``rk4(x, u, p, h, jacobians) -> (x_next, Ad, Bd)`` (compiled: one RK4 step
with its exact sensitivities, `rk4_generated`);
``stage_residuals(x, u, ref, jacobians=True, extra_rows=0) -> (r, Jx,
Ju)`` (Jx, Ju empty without ``jacobians``; ``extra_rows`` rows more at
the end, r unset and the Jacobians zero there, for a wrapper such as
`clearance.ClearanceModel` to fill);
``terminal_residuals(x, ref) -> (r, Jx)``; and the input constraint
``input_matrix (nc, nu), input_lower (nc,), input_upper (nc,)``.
Optionally ``plan_residuals(X, U, p, ref, h) -> (x_next, r, rN)``: the
first of `rk4`'s outputs at X[:N], U and the residuals' values (no
Jacobians) in one call, what a step on kept Jacobians needs; r must be
this model's ``stage_residuals(X[:N], U, ref, False)[0]``, rows a
wrapper adds included. A wrapper that passes attributes through
(``__getattr__``) and adds rows must therefore set its own
``plan_residuals`` (or None), as `clearance.ClearanceModel` does.
"""

import collections
import itertools

import numpy as np
import scipy.sparse as sparse

from bearing_formation.systems.mpc.kernels import (
    BLAS_SIZE,
    linearized_plan,
    linearized_vectors,
    pattern_products,
)


def rk4_step(model, x, u, p, h):
    """One RK4 step for stacked stages: (x_next, A_d, B_d) with the exact
    Jacobians of the discrete map (chain rule through the four stages)."""
    return model.rk4(x, u, p, h, True)


def rk4_values(model, x, u, p, h):
    """One RK4 step for stacked stages, values only."""
    return model.rk4(x, u, p, h, False)[0]


#: The QP's matrices of one linearisation, in stage blocks: the discrete
#: dynamics Jacobians Ad (N, nx, nx), Bd (N, nx, nu); the residual
#: Jacobians Jx (N, nr, nx), Ju (N, nr, nu), JN (nr_terminal, nx); the
#: Gauss-Newton Hessian blocks Hxx, Hxu, Huu (N, ...) and HN (nx, nx)
#: (without the regularisation). Never written into once made.
Jacobians = collections.namedtuple(
    "Jacobians", "Ad Bd Jx Ju JN Hxx Hxu Huu HN")


def rk4_pattern(A_pattern, B_pattern):
    """Structural nonzeros of RK4's discrete Jacobians (A^k up to k = 4)."""
    nx = A_pattern.shape[0]
    A = A_pattern.astype(int)
    reach = np.eye(nx, dtype=int)
    power = np.eye(nx, dtype=int)
    inputs = B_pattern.astype(int)
    total_B = inputs.copy()
    for _ in range(4):
        power = np.minimum(power @ A, 1)
        reach = np.minimum(reach + power, 1)
    for _ in range(3):
        inputs = np.minimum(A @ inputs, 1)
        total_B = np.minimum(total_B + inputs, 1)
    return reach.astype(bool), total_B.astype(bool)



#: Stamps of Jacobian refreshes, unique in the process (cache keys).
_GENERATIONS = itertools.count(1)

class _SparseLayout:
    """Builds a CSC matrix from blocks whose values change but whose
    structure is fixed: `slots` name each nonzero, `values[slot]` is set
    per step, `data()` returns the CSC data array."""

    def __init__(self, shape):
        self.shape = shape
        self.rows, self.cols, self.initial = [], [], []
        self.count = 0

    def add(self, rows, cols, values=0.0):
        """Adds entries (with constant or initial `values`); their slots."""
        rows = np.asarray(rows).ravel()
        cols = np.asarray(cols).ravel()
        slots = np.arange(self.count, self.count + rows.size)
        self.rows.append(rows)
        self.cols.append(cols)
        self.initial.append(np.broadcast_to(values, rows.shape).astype(float))
        self.count += rows.size
        return slots

    def finish(self):
        rows = np.concatenate(self.rows)
        cols = np.concatenate(self.cols)
        ids = np.arange(1, self.count + 1, dtype=float)
        matrix = sparse.csc_matrix((ids, (rows, cols)), shape=self.shape)
        if matrix.nnz != self.count:
            raise AssertionError("duplicate entries in a sparse layout")
        matrix.sort_indices()
        self.order = matrix.data.astype(int) - 1  # CSC position -> slot
        self.values = np.concatenate(self.initial)
        self.initial_values = self.values.copy()
        self.matrix = matrix
        return self

    def data(self):
        return self.values[self.order]

    def csc(self):
        return sparse.csc_matrix(
            (self.data(), self.matrix.indices, self.matrix.indptr),
            shape=self.shape)


def _block_indices(row_offsets, col_offsets, pattern):
    """Global (rows, cols) of a pattern placed at each pair of offsets."""
    local_rows, local_cols = np.nonzero(pattern)
    rows = row_offsets[:, None] + local_rows[None, :]
    cols = col_offsets[:, None] + local_cols[None, :]
    return rows, cols, local_rows, local_cols


class MultipleShootingQp:
    """The RTI quadratic program of one follower MPC, with fixed sparsity.

    ``stage_scale`` multiplies every stage cost (1 for the thesis' plain sum,
    h to weight stages by their duration as acados does).
    """

    REGULARIZATION = 1e-8  # keeps the Hessian positive definite

    def __init__(self, model, horizon, step, stage_weights, terminal_weights,
                 stage_scale=1.0):
        self.model = model
        self.N = N = int(horizon)
        self.h = float(step)
        nx, nu = model.nx, model.nu
        self.W = np.asarray(stage_weights, dtype=float) * stage_scale
        self.WN = np.array(terminal_weights, dtype=float)  # own copy
        if self.W.shape != (model.nr,) or self.WN.shape != (
                model.nr_terminal,):
            raise ValueError(
                f"weights must have {model.nr} stage and {model.nr_terminal} "
                f"terminal entries, got {self.W.shape} and {self.WN.shape}")
        if np.any(self.W < 0) or np.any(self.WN < 0) or not np.all(
                np.isfinite(np.concatenate([self.W, self.WN]))):
            raise ValueError("weights must be finite and non-negative")
        self.n = n = (N + 1) * nx + N * nu
        C = np.asarray(model.input_matrix, dtype=float)
        self.nc = nc = C.shape[0]
        self.m = m = (N + 1) * nx + N * nc
        self.x_offsets = np.arange(N + 1) * nx
        self.u_offsets = (N + 1) * nx + np.arange(N) * nu
        self._build_hessian_layout()
        self._build_constraint_layout(C)
        # The residual Jacobians' products (`kernels.gauss_newton`): the
        # weights are fixed from here on (a zero weight's rows are left out),
        # so they are read-only.
        self.W.setflags(write=False)
        self.WN.setflags(write=False)
        self._stage_products = pattern_products(
            model.residual_x_pattern, model.residual_u_pattern, self.W)
        self._terminal_products = pattern_products(
            model.terminal_x_pattern,
            np.zeros((model.nr_terminal, 0), dtype=bool), self.WN)
        self.lower = np.zeros(m)
        self.upper = np.zeros(m)
        self._C = C
        self._input_limits = (np.asarray(model.input_lower, dtype=float),
                              np.asarray(model.input_upper, dtype=float))
        self.z_bar = np.zeros(n)
        self.q = np.zeros(n)
        self._jacobians = None
        self._source_generation = -1  # key of the loaded Jacobians
        self._layouts_stale = False
        self.matrices_changed = True
        self._initial_bounds = (self.lower.copy(), self.upper.copy())

    # ---- structure ---------------------------------------------------
    def _build_hessian_layout(self):
        model, N = self.model, self.N
        nx, nu = model.nx, model.nu
        M = np.concatenate([model.residual_x_pattern,
                            model.residual_u_pattern], axis=1).astype(int)
        stage = np.minimum(M.T @ M, 1).astype(bool) | np.eye(nx + nu,
                                                              dtype=bool)
        terminal = np.minimum(model.terminal_x_pattern.T.astype(int)
                              @ model.terminal_x_pattern.astype(int),
                              1).astype(bool) | np.eye(nx, dtype=bool)
        layout = _SparseLayout((self.n, self.n))
        # Stage k couples (x_k, u_k): place its upper triangle.
        local_r, local_c = np.nonzero(np.triu(stage))

        def glob(local, k):
            # Local index in [0, nx + nu) of stage k -> global index.
            return np.where(local < nx, self.x_offsets[k] + local,
                            self.u_offsets[k] + local - nx)
        ks = np.arange(N)[:, None]
        rows = glob(local_r[None, :], ks)
        cols = glob(local_c[None, :], ks)
        self._stage_hess = (layout.add(rows, cols), local_r, local_c)
        term_r, term_c = np.nonzero(np.triu(terminal))
        self._terminal_hess = (
            layout.add(self.x_offsets[N] + term_r, self.x_offsets[N] + term_c),
            term_r, term_c)
        self._P_layout = layout.finish()

    def _build_constraint_layout(self, C):
        model, N = self.model, self.N
        nx = model.nx
        Ad_pattern, Bd_pattern = rk4_pattern(model.A_pattern, model.B_pattern)
        self.Ad_pattern, self.Bd_pattern = Ad_pattern, Bd_pattern
        layout = _SparseLayout((self.m, self.n))
        layout.add(np.arange((N + 1) * nx), np.arange((N + 1) * nx), 1.0)
        dyn_rows = nx + np.arange(N) * nx
        rows, cols, self._Ad_r, self._Ad_c = _block_indices(
            dyn_rows, self.x_offsets[:N], Ad_pattern)
        self._Ad_slots = layout.add(rows, cols)
        rows, cols, self._Bd_r, self._Bd_c = _block_indices(
            dyn_rows, self.u_offsets, Bd_pattern)
        self._Bd_slots = layout.add(rows, cols)
        con_rows = (N + 1) * nx + np.arange(N) * self.nc
        pattern = C != 0
        rows, cols, lr, lc = _block_indices(con_rows, self.u_offsets, pattern)
        layout.add(rows, cols, np.tile(C[lr, lc], N))
        self._A_layout = layout.finish()

    # ---- values --------------------------------------------------------
    def reset(self):
        """Back to the state after construction (for repeatable runs: a
        solver set up on it scales the problem the same way)."""
        for layout in (self._P_layout, self._A_layout):
            layout.values[:] = layout.initial_values
        self._layouts_stale = False
        self.q[:] = 0.0
        self.z_bar[:] = 0.0
        self.lower[:], self.upper[:] = self._initial_bounds
        self._jacobians = None
        self._source_generation = -1
        self.matrices_changed = True

    def linearize(self, x0, X, U, params, reference, update_matrices=True,
                  warm=None):
        """Rewrites the QP about the plan (X (N+1, nx), U (N, nu)).

        With ``update_matrices=False`` the Jacobians of the last full
        linearisation are kept (P and A unchanged, so OSQP need not
        factorise again); the defects F(x_k, u_k) and residuals are always
        evaluated at the current plan, so the QP stays exact there.

        ``warm``, a follower's `WarmStart`, holds those Jacobians: they are
        read from it and a refresh is stored in it, stamped with a
        ``generation`` unique in the process (copies of a warm start share
        it with the Jacobians, which are never written into).
        ``matrices_changed`` then tells the backends whether the matrices
        differ from those of the previous call, whichever warm start that
        was.
        """
        model, N = self.model, self.N
        reloaded = False
        if warm is not None:
            update_matrices = update_matrices or warm.jacobians is None
            if not update_matrices:
                reloaded = warm.generation != self._source_generation
                if reloaded:
                    self._jacobians = warm.jacobians
                    self._layouts_stale = True
        refresh = update_matrices or self._jacobians is None
        fused = None if refresh else getattr(model, "plan_residuals", None)
        if fused is not None:  # kept Jacobians: the values, in one call
            X_next, r, rN = fused(X, U, params, reference, self.h)
        else:
            X_next, Ad, Bd = model.rk4(X[:N], U, params, self.h, refresh)
            r, Jx, Ju = model.stage_residuals(X[:N], U, reference, refresh)
            rN, JN = model.terminal_residuals(X[N], reference)
        if not refresh:  # the gradient J^T W r with the kept Jacobians
            kept = self._jacobians
            Jx, Ju, JN = kept.Jx, kept.Ju, kept.JN
        # Gauss-Newton gradient (and with a refresh the Hessian) and the
        # QP's vectors, in deviations dz from the plan: dx_0 = x0 - xb_0
        # and dx_{k+1} - Ad dx_k - Bd du_k = F(xb_k, ub_k) - xb_{k+1}.
        arguments = (
            np.asarray(x0, dtype=float), X, U, X_next, r, Jx, Ju,
            np.ascontiguousarray(rN, dtype=float),
            np.ascontiguousarray(JN, dtype=float), self.W, self.WN,
            self._stage_products, self._terminal_products)
        vectors = (self._C, *self._input_limits, self.q, self.lower,
                   self.upper)
        if refresh:
            self.z_bar, Hxx, Hxu, Huu, HN = linearized_vectors(
                *arguments, True, *vectors)
            self._jacobians = Jacobians(Ad, Bd, Jx, Ju, JN, Hxx, Hxu, Huu,
                                        HN[0])
            self._layouts_stale = True
            self.matrices_changed = True
            if warm is not None:
                warm.jacobians = self._jacobians
                warm.generation = next(_GENERATIONS)
                warm.steps_since_refresh = 0
        else:
            self.z_bar = linearized_plan(*arguments, *vectors)
            self.matrices_changed = reloaded
        if warm is not None:
            warm.steps_since_refresh += 1
            self._source_generation = warm.generation
        elif refresh:  # Jacobians of no warm start: the next one reloads
            self._source_generation = -1

    def _write_layouts(self):
        jac = self._jacobians
        A_values = self._A_layout.values
        A_values[self._Ad_slots] = -jac.Ad[:, self._Ad_r, self._Ad_c].ravel()
        A_values[self._Bd_slots] = -jac.Bd[:, self._Bd_r, self._Bd_c].ravel()
        nx, nu = self.model.nx, self.model.nu
        H = np.empty((self.N, nx + nu, nx + nu))
        H[:, :nx, :nx], H[:, nx:, nx:] = jac.Hxx, jac.Huu
        H[:, :nx, nx:] = jac.Hxu
        H[:, nx:, :nx] = jac.Hxu.transpose(0, 2, 1)
        H += self.REGULARIZATION * np.eye(nx + nu)[None]
        slots, lr, lc = self._stage_hess
        self._P_layout.values[slots] = H[:, lr, lc].ravel()
        HN = jac.HN + self.REGULARIZATION * np.eye(nx)
        slots, lr, lc = self._terminal_hess
        self._P_layout.values[slots] = HN[lr, lc]
        self._layouts_stale = False

    @property
    def P_layout(self):
        """Upper triangle of the QP Hessian (fixed sparsity)."""
        if self._layouts_stale:
            self._write_layouts()
        return self._P_layout

    @property
    def A_layout(self):
        """Constraint matrix: gap, dynamics, input limits (fixed sparsity)."""
        if self._layouts_stale:
            self._write_layouts()
        return self._A_layout

    def hessian(self):
        """The QP's Hessian as a dense symmetric matrix (the layout holds
        its upper triangle)."""
        upper = self.P_layout.csc().toarray()
        return upper + np.triu(upper, 1).T

    def split(self, z):
        """(X (N+1, nx), U (N, nu)) from the stacked decision vector."""
        nx, nu, N = self.model.nx, self.model.nu, self.N
        return (z[:(N + 1) * nx].reshape(N + 1, nx),
                z[(N + 1) * nx:].reshape(N, nu))

    def stack(self, X, U):
        return np.concatenate([X.ravel(), U.ravel()])

    def cost(self, X, U, reference):
        """The nonlinear least-squares cost of a plan (for checks)."""
        r, _, _ = self.model.stage_residuals(X[:self.N], U, reference)
        rN, _ = self.model.terminal_residuals(X[self.N], reference)
        return 0.5 * np.sum(self.W * r**2) + 0.5 * np.sum(self.WN * rN**2)

    def shift_duals(self, y):
        """Duals of the previous QP shifted one interval (warm start)."""
        nx, nc, N = self.model.nx, self.nc, self.N
        y = y.copy()
        dyn = y[nx:(N + 1) * nx].reshape(N, nx)
        dyn[:-1] = dyn[1:].copy()
        con = y[(N + 1) * nx:].reshape(N, nc)
        con[:-1] = con[1:].copy()
        return y


def flop_counts(qp):
    """Floating-point operations of one full real-time iteration of `qp`
    (Jacobians refreshed, one Riccati factorisation, one solve), in MFLOP,
    by part: ``sensitivities`` (the RK4 chain rule through the four stages,
    `rk4_generated`: the products A_i J_{i-1} over the structural nonzeros
    of the continuous Jacobian A),
    ``gauss_newton`` (J^T W J and J^T W r over the residual rows'
    nonzeros), ``factor`` (`kernels.riccati_factor`: the congruence
    [B A]^T P [B A], dense by BLAS from `BLAS_SIZE`, over the nonzeros of
    Ad and Bd below; Quu^-1, K and Qux^T K), ``solve``
    (`kernels.riccati_solve`: backward and forward sweep) and ``total``.
    A multiply-add counts two; the model's own evaluations (trigonometry,
    4 per stage) and the active set's bookkeeping are not counted, and each
    further active-set iteration adds a factor and a solve. A 4x4 inverse
    is counted as 2 nu^3."""
    model, N = qp.model, qp.N
    nx, nu = model.nx, model.nu
    nz = nx + nu
    dense = nx >= BLAS_SIZE
    nnz_A = int(np.count_nonzero(model.A_pattern))
    # J_i = [A_i | B_i] + c h A_i J_{i-1} (3 products, 3 updates) and
    # h/6 (J_1 + 2 J_2 + 2 J_3 + J_4) + I.
    sensitivities = 3 * (2 * nnz_A * nz + 2 * nx * nz) + 8 * nx * nz
    rows = np.concatenate([model.residual_x_pattern,
                           model.residual_u_pattern], axis=1)
    per_row = rows.sum(axis=1)
    # H += w J_r^T J_r (upper triangle and its mirror) and g += w r J_r.
    gauss_newton = int(np.sum(2 * per_row**2 + 3 * per_row))
    terminal = model.terminal_x_pattern.sum(axis=1)
    gauss_newton_terminal = int(np.sum(2 * terminal**2 + 3 * terminal))
    # P M (dense) and M^T (P M), M = [B A] (nx x nz), dense or over M's
    # nonzeros; then Quu, Qux, the inverse, K and P = Hxx + A^T P A +
    # Qux^T K made symmetric.
    nnz_M = nx * nz if dense else int(np.count_nonzero(qp.Ad_pattern)
                                      + np.count_nonzero(qp.Bd_pattern))
    factor = (2 * nx * nx * nz + 2 * nz * nnz_M
              + nu**2 + nu * nx + 2 * nu**3 + 2 * nu**2 * nx
              + 2 * nx**2 * nu + 2 * nx**2)
    solve = (2 * nx * nu + 2 * nx**2 + 2 * nx * nu + 2 * nu**2  # backward
             + 4 * nx * nu + 2 * nx**2
             + 2 * nu * nx + 2 * nx**2 + 2 * nx * nu)  # forward
    counts = {"sensitivities": N * sensitivities,
              "gauss_newton": N * gauss_newton + gauss_newton_terminal,
              "factor": N * factor, "solve": N * solve}
    counts = {key: value / 1e6 for key, value in counts.items()}
    counts["total"] = sum(counts.values())
    return counts


def flops_per_step(qp):
    """MFLOP of one full real-time iteration of `qp` (see `flop_counts`)."""
    return flop_counts(qp)["total"]
