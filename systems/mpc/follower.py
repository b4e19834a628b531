"""The LeafSystem shared by the follower MPCs: a periodic real-time
iteration whose command and plan live in discrete state."""

import os
import time

import numpy as np
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.checks import require_positive
from bearing_formation.systems.mpc.ocp import MultipleShootingQp
from bearing_formation.systems.mpc.result import SolverError
from bearing_formation.systems.mpc.solvers import NLP_SOLVERS, make_backend


_BLAS_LIMITED = False


def limit_blas_threads():
    """Limits the BLAS thread pool to one thread (once per process).

    The MPCs multiply and factorise matrices of a few hundred rows, where
    BLAS threads only add synchronisation: on a 2-core machine with the
    other core busy, a 160 x 160 Cholesky took 250 ms with OpenBLAS threads
    and 0.1 ms without. Set BEARING_FORMATION_BLAS_THREADS to choose
    another count (0 leaves the pool alone).
    """
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    _BLAS_LIMITED = True
    threads = int(os.environ.get("BEARING_FORMATION_BLAS_THREADS", "1"))
    if threads > 0:
        import scipy.linalg  # noqa: F401  (loads SciPy's own BLAS first)
        from threadpoolctl import threadpool_limits
        threadpool_limits(threads, user_api="blas")


def diagonal_weights(defaults, overrides, name):
    """Merges user weight overrides (name -> list of diagonal entries) into
    the defaults; raises ValueError naming a bad key or value."""
    weights = {key: np.asarray(value, dtype=float)
               for key, value in defaults.items()}
    for key, value in (overrides or {}).items():
        if key not in weights:
            raise ValueError(f"{name} weights: unknown weight {key!r}; known: "
                             f"{', '.join(weights)}")
        try:
            array = np.asarray(value, dtype=float).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"{name} weights.{key} must be numbers, got "
                             f"{value!r}") from None
        if array.size == 1:
            array = np.full(weights[key].size, array[0])
        if array.shape != weights[key].shape:
            raise ValueError(
                f"{name} weights.{key} must have {weights[key].size} entries, "
                f"got {array.size}")
        if not np.all(np.isfinite(array)) or np.any(array < 0):
            raise ValueError(f"{name} weights.{key} must be finite and "
                             f"non-negative, got {value!r}")
        weights[key] = array
    return weights


class FollowerMpc(LeafSystem):
    """Base of the follower MPCs (float only: it calls a solver).

    Every ``period`` seconds it reads its inputs, linearises the prediction
    model about the previous plan shifted by one interval, solves one QP
    (or the full NLP for IPOPT/SNOPT) and stores the first input in the
    discrete state behind the ``command`` output, so the output is not
    direct feedthrough. When a solve fails (the backend reports no success
    or raises `SolverError`), returns non-finite values or leaves the
    input bounds, the shifted previous plan is applied instead and the
    failure is counted; any other exception is a bug and propagates. The QP duals used for the next warm start
    are a solver cache outside the context.
    """

    DEFAULT_SOLVER = "riccati"

    def __init__(self, model, horizon, period, stage_weights,
                 terminal_weights, solver="osqp", stage_scale=1.0,
                 jacobian_interval=1):
        super().__init__()
        limit_blas_threads()
        require_positive("MPC period", period)
        self.model = model
        if solver == "auto":
            solver = self.DEFAULT_SOLVER
        self.solver_name = solver
        self.period = float(period)
        self.qp = MultipleShootingQp(model, horizon, period, stage_weights,
                                     terminal_weights, stage_scale)
        self.backend = make_backend(self.qp, solver)
        if isinstance(jacobian_interval, bool) or not isinstance(
                jacobian_interval, int) or jacobian_interval < 1:
            raise ValueError(f"jacobian_interval must be a positive integer, "
                             f"got {jacobian_interval!r}")
        self.jacobian_interval = jacobian_interval
        self._command_index = self.DeclareDiscreteState(model.nu)
        self._plan_index = self.DeclareDiscreteState(self.qp.n + 1)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self._y = None
        # Set to a list to keep every step's (x0, params, reference, plan),
        # e.g. to replay the same problems in a benchmark.
        self.record = None
        self._warmed_up = False
        self._input_box = self._command_box(model)
        self.reset_statistics()

    def set_bearing_velocity_gain(self, gain):
        """k of the bearing guidance added to the velocity to match."""
        if not gain >= 0 or not np.isfinite(gain):
            raise ValueError("bearing_velocity_gain must be finite and "
                             f"non-negative, got {gain!r}")
        self.bearing_velocity_gain = float(gain)

    def check_distance(self, distance):
        if not distance > 0 or not np.isfinite(distance):
            raise RuntimeError(
                f"{self.get_name()}: distance input must be positive and "
                f"finite, got {distance!r}")

    def declare_command_output(self, name="command"):
        return self.DeclareStateOutputPort(name, self._command_index)

    # ---- subclasses -------------------------------------------------
    def read_problem(self, context):
        """(x0, dynamics params, reference) from the input ports."""
        raise NotImplementedError

    def initial_input(self, reference):
        raise NotImplementedError

    # ---- the real-time iteration ------------------------------------
    def reset(self, context):
        """Clears the plan and the statistics and sets the command to the
        initial guess of the first solve (call before a run, once the
        agents' initial states are in the context)."""
        x0, params, reference = self.read_problem(context)
        if not self._warmed_up:
            # One throw-away step loads the compiled kernels (and LAPACK),
            # so that the first step of the run is timed like the others.
            self.qp.reset()
            self.backend = make_backend(self.qp, self.solver_name)
            record, self.record = self.record, None
            self.step(x0, params, reference, np.zeros(self.qp.n + 1))
            self.record, self._warmed_up = record, True
        self.reset_statistics()
        self._y = None
        # A fresh solver: OSQP's step size and the active set adapt during a
        # run, and the same seed must give the same run.
        self.qp.reset()
        self.backend = make_backend(self.qp, self.solver_name)
        context.SetDiscreteState(self._plan_index,
                                 np.zeros(self.qp.n + 1))
        context.SetDiscreteState(
            self._command_index,
            np.clip(self.initial_input(reference), *self._input_box))

    def reset_statistics(self):
        self.step_times, self.linearize_times = [], []
        self.solve_times, self.iterations = [], []
        self.solves = 0
        self.failures = 0

    def _guess(self, plan, x0, reference):
        qp, N = self.qp, self.qp.N
        if plan[0] == 0.0:  # no plan yet
            X = np.tile(x0, (N + 1, 1))
            U = np.tile(self.initial_input(reference), (N, 1))
            return X, U
        # Shifted by one interval, the last stage repeated.
        X_old, U_old = qp.split(plan[1:])
        X, U = np.empty_like(X_old), np.empty_like(U_old)
        X[:-1], X[-1] = X_old[1:], X_old[-1]
        U[:-1], U[-1] = U_old[1:], U_old[-1]
        return X, U

    def _within_bounds(self, U):
        model = self.model
        values = U @ np.asarray(model.input_matrix).T
        # (An infinite bound on one side: the scale of the other.)
        scale = np.where(np.isfinite(model.input_upper), model.input_upper,
                         model.input_lower)
        tol = 1e-4 * (1.0 + np.abs(scale))
        return bool((values <= model.input_upper + tol).all()
                    and (values >= model.input_lower - tol).all())

    def step(self, x0, params, reference, plan):
        """One real-time iteration; returns (command, new plan)."""
        if self.record is not None:
            self.record.append((x0.copy(), dict(params), dict(reference),
                                plan.copy()))
        start = time.perf_counter()
        X, U = self._guess(plan, x0, reference)
        refresh = self.solves % self.jacobian_interval == 0
        self.qp.linearize(x0, X, U, params, reference, refresh)
        linearized = time.perf_counter()
        X[0] = x0
        z_guess = self.qp.stack(X, U)
        y_guess = None if self._y is None else self.qp.shift_duals(self._y)
        try:
            if self.solver_name in NLP_SOLVERS:
                result = self.backend.solve(z_guess, y_guess, x0, params,
                                            reference)
            else:
                result = self.backend.solve(z_guess, y_guess)
        except SolverError:
            result = None
        ok = result is not None and result.usable
        if ok:
            X_new, U_new = self.qp.split(result.z)
            ok = self._within_bounds(U_new)
        self.solves += 1
        if ok:
            self._y = result.y
            command = np.clip(U_new[0], *self._input_box)
            new_plan = np.concatenate([[1.0], result.z])
            self.iterations.append(result.iterations)
        else:
            self.failures += 1
            self._y = None
            command = np.clip(U[0], *self._input_box)
            new_plan = np.concatenate([[1.0], self.qp.stack(X, U)])
        done = time.perf_counter()
        self.step_times.append(done - start)
        self.linearize_times.append(linearized - start)
        self.solve_times.append(done - linearized)
        return command, new_plan

    @staticmethod
    def _command_box(model):
        """Per-input box implied by the input constraints (for clipping)."""
        C = np.asarray(model.input_matrix)
        if C.shape[0] == C.shape[1] and np.allclose(C, np.eye(C.shape[0])):
            return model.input_lower, model.input_upper
        return np.full(C.shape[1], -np.inf), np.full(C.shape[1], np.inf)

    def update_extra_state(self, context, discrete_state):
        """Subclasses' own discrete state, updated before each step."""

    def _update(self, context, discrete_state):
        self.update_extra_state(context, discrete_state)
        x0, params, reference = self.read_problem(context)
        plan = context.get_discrete_state(self._plan_index).get_value()
        command, new_plan = self.step(x0, params, reference, plan)
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._plan_index, new_plan)

    def statistics(self):
        """The `summary.json` entry: solves, failures, step times [s]."""
        times = np.asarray(self.step_times)
        if times.size == 0:
            step = {"median": None, "p95": None, "max": None}
        else:
            step = {"median": float(np.median(times)),
                    "p95": float(np.percentile(times, 95)),
                    "max": float(np.max(times))}
        return {"solves": int(self.solves), "failures": int(self.failures),
                "solver": self.solver_name, "step_time_s": step}
