"""The LeafSystem shared by the follower MPCs: a periodic real-time
iteration whose whole warm start lives in the Context.

Drake's rule: state lives in the Context, member fields are configuration.
The command, the plan and the solver statistics are discrete state; the
rest of what one iteration hands the next (QP duals, the Jacobians of the
last refresh and the steps since, the backend's multipliers, active set and
factor) is one `WarmStart` in abstract state. An initialization event sets
all of it from the context's inputs, so `Simulator.Initialize()` is all a
run needs, and one diagram serves many contexts (Monte Carlo, two
simulators side by side, a context set back and run again). What sits on
the system is scratch, overwritten before use, and caches keyed to the
`WarmStart` they were computed from."""

import math
import os
from array import array
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.checks import require_positive
from bearing_formation.systems.mpc.kernels import checked_plan, shifted_plan
from bearing_formation.systems.mpc.ocp import MultipleShootingQp
from bearing_formation.systems.mpc.result import SolverFailure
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


class WarmStart:
    """What one real-time iteration hands the next (abstract state).

    Never changed once in a Context: a step works on `next()`, a new
    `WarmStart` sharing the arrays (they are never written in place: every
    step stores new ones), and stores that. So Drake's copies (two per
    unrestricted update, one per context clone) can be the object itself:
    a deep copy costs 2 us of a 1-ms step, 2 % of the team's run."""

    def __init__(self):
        self.duals = None  # the QP's constraint duals (OSQP), unshifted
        self.jacobians = None  # of the last refresh (see MultipleShootingQp)
        self.generation = 0  # stamp of the Jacobians' refresh (cache key)
        self.steps_since_refresh = 0
        self.solver = {}  # the backend's own: multipliers, factor, rho
        # Rows binding at the last refresh (None with a refresh every step).
        self.clearance_active = None
        # The clearance rows' multiplier estimates (N, K) [m/s] of the
        # last plan, unshifted (`ClearanceModel.offsets`).
        self.clearance_offsets = None

    def __deepcopy__(self, memo):
        return self

    def next(self):
        """A copy the next step may change (its ``solver`` dict too)."""
        other = WarmStart.__new__(WarmStart)
        other.__dict__.update(self.__dict__)
        other.solver = dict(self.solver)
        return other


class StepRecorder:
    """Wall-clock times of the steps of one MPC (not state: measurements
    a caller asks for). ``problems``, when a list, also keeps every step's
    (x0, params, reference, plan), e.g. to replay them in a benchmark;
    with `detail` (by default when it keeps problems) the linearisation
    and solve times and the QP iterations of each step are kept too.

    Typed arrays, 4 bytes a time (a list of floats takes 32): a 500-s
    run of three followers times 1.5 million steps."""

    def __init__(self, keep_problems=False, detail=None):
        self.detail = bool(keep_problems if detail is None else detail)
        self.step_times = array("f")
        self.linearize_times = array("f") if self.detail else None
        self.solve_times = array("f") if self.detail else None
        self.iterations = array("l") if self.detail else None
        self.problems = [] if keep_problems else None


#: Layout of the ``solver_statistics`` output.
STATISTICS = ("solves", "failures", "consecutive_failures",
              "last_iterations")

#: Layout of the ``fault_handling`` output: steps the bearing was predicted
#: (no measurement), outliers rejected by the gate, consecutive rejections,
#: the largest age of the leader's message seen [s], forced solver
#: failures, the longest run of consecutive failures, cold restarts.
FAULT_HANDLING = ("predicted_steps", "rejected_bearings",
                  "consecutive_rejections", "max_message_age",
                  "forced_failures", "max_consecutive_failures",
                  "cold_restarts")


class FollowerMpc(LeafSystem):
    """Base of the follower MPCs (float only: it calls a solver).

    Every ``period`` seconds it reads its inputs, linearises the prediction
    model about the previous plan shifted by one interval, solves one QP
    (or the full NLP for IPOPT/SNOPT) and stores the first input in the
    discrete state behind the ``command`` output, so the output is not
    direct feedthrough. When a solve fails (the solver reports failure or
    raises `SolverFailure`, returns non-finite values or leaves the input
    bounds) the shifted previous plan is applied instead and the failure
    is counted; any other exception propagates. ``solver_statistics`` outputs
    [solves, failures, consecutive failures, QP iterations of the last
    step]. State: see the module docstring.

    ``jacobian_interval`` k: the Jacobians (and the Riccati factor) are
    refreshed every k steps, the defects and residuals every step (1 is
    the thesis' full real-time iteration). The scenarios use 10: over 50 s
    of `team` the errors agree with those of 1 to the third digit, at
    about half the quadrotor follower's median step time and 40 % of its
    mean (README, "Follower MPCs").
    """

    DEFAULT_SOLVER = "riccati"

    def __init__(self, model, horizon, period, stage_weights,
                 terminal_weights, solver="osqp", stage_scale=1.0,
                 jacobian_interval=1):
        super().__init__()
        require_positive("MPC period", period)
        self.model = model
        #: The `ClearanceRows` of the model, or None (configuration: looked
        #: up several times a step).
        self.clearance = getattr(model, "rows", None)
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
        self._statistics_index = self.DeclareDiscreteState(len(STATISTICS))
        # [last, largest, steps with any] clearance slack [m/s] (see
        # `clearance.py`; zeros without clearance rows).
        self._slack_index = self.DeclareDiscreteState(3)
        self._warm_start_index = self.DeclareAbstractState(
            AbstractValue.Make(WarmStart()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0,
                                                    self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        #: A `StepRecorder` to time the steps (the caller's; None: untimed).
        self.recorder = None
        self._warmed_up = False
        self._default_discrete = None
        self._input_box = self._command_box(model)
        # The input limits widened by 1e-4 (1 + |bound|) (an infinite bound
        # on one side: the scale of the other), for `_solve`.
        scale = np.where(np.isfinite(model.input_upper), model.input_upper,
                         model.input_lower)
        tol = 1e-4 * (1.0 + np.abs(scale))
        self._tolerant_limits = (
            np.ascontiguousarray(model.input_matrix, dtype=float),
            np.asarray(model.input_lower - tol, dtype=float),
            np.asarray(model.input_upper + tol, dtype=float))

    def set_bearing_velocity_gain(self, gain):
        """k of the bearing guidance added to the velocity to match."""
        if not gain >= 0 or not np.isfinite(gain):
            raise ValueError("bearing_velocity_gain must be finite and "
                             f"non-negative, got {gain!r}")
        self.bearing_velocity_gain = float(gain)

    def problem_arrays(self, entries, neighbour_states=None):
        """The float arrays of the (name, value, size) `entries` (the
        arguments of a public `problem`), contiguous, then
        `neighbour_states` (6 per neighbour of the clearance rows, or
        None); raises a ValueError naming a value of another shape (the
        kernels index unchecked)."""
        arrays = []
        for name, value, size in entries:
            array = np.asarray(value, dtype=float)
            if array.shape != (size,):
                raise ValueError(f"{self.get_name()}: {name} must have "
                                 f"{size} entries, got {value!r}")
            # A strided view would compile the kernels a second time.
            arrays.append(np.ascontiguousarray(array))
        rows = self.clearance
        if neighbour_states is not None and rows is not None and \
                rows.neighbours:
            neighbour_states = np.asarray(neighbour_states,
                                          dtype=float).ravel()
            if neighbour_states.size != 6 * len(rows.neighbours):
                raise ValueError(
                    f"{self.get_name()}: neighbour_states must have 6 "
                    f"entries per neighbour ({len(rows.neighbours)}), got "
                    f"{neighbour_states!r}")
        arrays.append(neighbour_states)
        return arrays

    def check_distance(self, distance):
        # Comparisons, not np.isfinite (0.6 us a step): NaN fails both.
        if not 0.0 < distance < math.inf:
            raise RuntimeError(
                f"{self.get_name()}: distance input must be positive and "
                f"finite, got {distance!r}")

    def declare_command_output(self, name="command"):
        """The ``command`` and ``solver_statistics`` outputs, and the
        optional fault inputs (after the subclass' own inputs):
        ``bearing_valid`` (1: the bearing input is a measurement),
        ``fault_draw`` (uniform on [0, 1]: forced solver failures) and
        ``message_age`` [s], with the ``fault_handling`` output."""
        # The subclass' inputs, kept (a port lookup costs a microsecond).
        self._problem_ports = [self.get_input_port(i)
                               for i in range(self.num_input_ports())]
        self._bearing_port = self.GetInputPort("bearing")
        self._neighbour_port = self.GetInputPort("neighbour_states") \
            if self.HasInputPort("neighbour_states") else None
        port = self.DeclareStateOutputPort(name, self._command_index)
        self.DeclareStateOutputPort("solver_statistics",
                                    self._statistics_index)
        self._valid_port = self.DeclareVectorInputPort("bearing_valid", 1)
        self._draw_port = self.DeclareVectorInputPort("fault_draw", 1)
        self._age_port = self.DeclareVectorInputPort("message_age", 1)
        self._fault_index = self.DeclareDiscreteState(len(FAULT_HANDLING))
        self.DeclareStateOutputPort("fault_handling", self._fault_index)
        self.DeclareStateOutputPort("clearance_slack", self._slack_index)
        # Plain ints for `_update`'s list of the groups' vectors (a list
        # indexed by a DiscreteStateIndex costs 0.3 us).
        self._group_numbers = tuple(int(index) for index in (
            self._command_index, self._plan_index, self._statistics_index,
            self._slack_index, self._fault_index))
        return port

    # ---- faults (issue 16) --------------------------------------------
    #: Chord between a measured and the predicted bearing above which the
    #: measurement is rejected as an outlier; one step moves the bearing by
    #: about |v| Ts / d (3e-3 at 0.5 m/s, 0.15 m, 1 ms).
    innovation_gate = 0.1
    #: Consecutive rejections after which a measurement is accepted again
    #: (the prediction itself may have drifted, e.g. after a dropout).
    max_rejections = 20
    #: Consecutive failed steps after which the plan and warm start are
    #: dropped and the next step starts cold from the measured state.
    max_consecutive_fallbacks = 5
    #: Probability of a forced solver failure per step (fault injection;
    #: needs the ``fault_draw`` input).
    forced_failure_probability = 0.0

    def bearing_input(self, context):
        """The bearing the follower uses: the input, or in a step without a
        valid measurement (or with one the gate rejects) the prediction."""
        if self._bearing_override is not None:
            return self._bearing_override
        return self._bearing_port.Eval(context)

    _bearing_override = None

    def _predicted_bearing(self, plan):
        """g one step on from the last plan (its own model, the leader's
        last message), or None without a plan."""
        if plan[0] == 0.0:
            return None
        X, _ = self.qp.split(plan[1:])
        g = X[1, 0:3]
        norm = np.linalg.norm(g)
        if not np.isfinite(norm) or norm < 1e-9:
            return None
        return g / norm

    def _handled_bearing(self, context, plan, faults):
        """The bearing of this step (None: the input as it is), updating
        the `FAULT_HANDLING` counters in `faults`."""
        if self._age_port.HasValue(context):
            faults[3] = max(faults[3], float(self._age_port.Eval(context)[0]))
        if not self._valid_port.HasValue(context):
            return None
        measured = self._bearing_port.Eval(context)
        predicted = self._predicted_bearing(plan)
        if self._valid_port.Eval(context)[0] < 0.5:
            faults[0] += 1
            return self.desired_bearing.copy() if predicted is None \
                else predicted
        if predicted is not None and faults[2] < self.max_rejections and \
                np.linalg.norm(measured - predicted) > self.innovation_gate:
            faults[1] += 1
            faults[2] += 1
            return predicted
        faults[2] = 0
        return None

    # ---- clearance rows (`clearance.py`) -----------------------------
    @staticmethod
    def with_clearance(model, clearance, point_velocity, x_columns,
                       u_columns):
        """The model with `clearance`'s rows appended (the model itself
        without rows) and the weights of those rows."""
        if clearance is None or clearance.count == 0:
            return model, np.zeros(0)
        from bearing_formation.systems.mpc.clearance import ClearanceModel
        return (ClearanceModel(model, clearance, point_velocity, x_columns,
                               u_columns),
                np.full(clearance.count, clearance.weight))

    # ---- subclasses -------------------------------------------------
    def read_problem(self, context):
        """(x0, dynamics params, reference) from the input ports."""
        raise NotImplementedError

    def read_inputs(self, context, discrete_state):
        """`update_extra_state`, then `read_problem` (a subclass may fuse
        the two)."""
        self.update_extra_state(context, discrete_state)
        return self.read_problem(context)

    def initial_input(self, reference):
        raise NotImplementedError

    def update_extra_state(self, context, discrete_state):
        """Subclasses' own discrete state, updated before each step."""

    def applied_command(self, command, discrete_state):
        """The command sent to the plant from the MPC's first input (a
        subclass may add a compensation)."""
        return command

    # ---- the real-time iteration ------------------------------------
    def _initialize(self, context, state):
        """Initialization event: every discrete group back to its default,
        a fresh warm start, the command at the first guess (the agents'
        initial states are in the context by now)."""
        if self._default_discrete is None:
            defaults = self.AllocateDiscreteVariables()
            self._default_discrete = [
                defaults.get_vector(i).CopyToVector()
                for i in range(defaults.num_groups())]
        discrete = state.get_mutable_discrete_state()
        for i, value in enumerate(self._default_discrete):
            discrete.set_value(i, value)
        if self._valid_port.HasValue(context) and \
                self._valid_port.Eval(context)[0] < 0.5:
            self._bearing_override = self.desired_bearing.copy()
        try:
            x0, params, reference = self.read_problem(context)
        finally:
            self._bearing_override = None
        if not self._warmed_up:
            # One throw-away step loads the compiled kernels (and LAPACK),
            # so that the first step of the run is timed like the others;
            # with an interval, a linearisation on its kept Jacobians loads
            # theirs (`linearized_plan`, the model's `plan_residuals`; no
            # solve: OSQP keeps its duals).
            recorder, self.recorder = self.recorder, None
            warm, no_plan = WarmStart(), np.zeros(self.qp.n + 1)
            self.step(x0, params, reference, no_plan, warm)
            if self.jacobian_interval > 1:
                X, U = self._guess(no_plan, x0, reference)
                self.qp.linearize(x0, X, U, params, reference, False, warm)
            self.recorder, self._warmed_up = recorder, True
        state.get_mutable_abstract_state(self._warm_start_index).set_value(
            WarmStart())
        discrete.set_value(
            self._command_index,
            np.clip(self.initial_input(reference), *self._input_box))

    def _guess(self, plan, x0, reference):
        qp, N = self.qp, self.qp.N
        if plan[0] == 0.0:  # no plan yet
            X = np.tile(x0, (N + 1, 1))
            U = np.tile(self.initial_input(reference), (N, 1))
            return X, U
        # Shifted by one interval, the last stage repeated.
        return shifted_plan(plan, N, qp.model.nx, qp.model.nu)

    def _solve(self, z_guess, warm, x0, params, reference):
        """(the backend's result, the command from its first input, the
        new plan [1, z]), or SolverFailure when it is unusable (the inputs
        checked against the limits widened by 1e-4 (1 + |bound|))."""
        y_guess = None if warm.duals is None else \
            self.qp.shift_duals(warm.duals)
        if self.solver_name in NLP_SOLVERS:
            result = self.backend.solve(z_guess, y_guess, x0, params,
                                        reference)
        else:
            result = self.backend.solve(z_guess, y_guess, warm)
        if not result.success:
            raise SolverFailure(f"solver reported {result.status}")
        status, command, plan = checked_plan(
            np.ascontiguousarray(result.z, dtype=float), self.qp.N,
            self.model.nx, *self._tolerant_limits, *self._input_box)
        if status == 1:
            raise SolverFailure("non-finite solution")
        if status == 2:
            raise SolverFailure("solution outside the input bounds")
        return result, command, plan

    def step(self, x0, params, reference, plan, warm, force_failure=False):
        """One real-time iteration from `plan` and the `WarmStart` `warm`
        (updated in place: its arrays replaced, never written into).
        Returns (command, new plan, solved, QP iterations). With
        `force_failure` the solve is skipped and the step fails (fault
        injection)."""
        recorder = self.recorder
        if recorder is not None and recorder.problems is not None:
            recorder.problems.append((x0.copy(), dict(params),
                                      dict(reference), plan.copy()))
        start = time.perf_counter()
        if np.shape(plan) != (self.qp.n + 1,):  # the kernels index unchecked
            raise ValueError(f"plan must have shape ({self.qp.n + 1},) "
                             f"([flag, z]), got {np.shape(plan)}")
        X, U = self._guess(plan, x0, reference)
        refresh = warm.jacobians is None or \
            warm.steps_since_refresh >= self.jacobian_interval
        if self.clearance is not None:
            reference = self.model.with_offsets(reference,
                                                warm.clearance_offsets)
            # A clearance row switching on or off: new Jacobians now (with
            # a refresh every step there is nothing to compare).
            if self.jacobian_interval > 1:
                active = self.model.active_rows(X, U, reference)
                # (Bytes compared: a K-row mask, 0.2 against 2.5 us.)
                refresh = refresh or warm.clearance_active is None or \
                    active.tobytes() != warm.clearance_active.tobytes()
                if refresh:
                    warm.clearance_active = active
            else:  # nothing kept to compare should the interval grow again
                warm.clearance_active = None
        self.qp.linearize(x0, X, U, params, reference, refresh, warm)
        linearized = time.perf_counter()
        X[0] = x0
        z_guess = self.qp.stack(X, U)
        try:
            if force_failure:
                raise SolverFailure("forced failure (fault injection)")
            result, command, new_plan = self._solve(z_guess, warm, x0,
                                                    params, reference)
        except SolverFailure:  # counted: the shifted plan is applied
            warm.duals = None
            command = self._clip(U[0])
            new_plan = np.concatenate([[1.0], self.qp.stack(X, U)])
            solved, iterations = False, 0
        else:
            warm.duals = result.y
            solved, iterations = True, int(result.iterations)
        if self.clearance is not None:  # the multiplier update
            warm.clearance_offsets = self.model.offsets(
                *self.qp.split(new_plan[1:]), reference) if solved else \
                reference["clearance_offsets"]
        if recorder is not None:
            done = time.perf_counter()
            recorder.step_times.append(done - start)
            if recorder.detail:
                recorder.linearize_times.append(linearized - start)
                recorder.solve_times.append(done - linearized)
                if solved:
                    recorder.iterations.append(iterations)
        return command, new_plan, solved, iterations

    def _clip(self, command):
        # np.clip's dispatch costs twice these two ufuncs.
        lower, upper = self._input_box
        return np.minimum(np.maximum(command, lower), upper)

    @staticmethod
    def _command_box(model):
        """Per-input box implied by the input constraints (for clipping)."""
        C = np.asarray(model.input_matrix)
        if C.shape[0] == C.shape[1] and np.allclose(C, np.eye(C.shape[0])):
            return model.input_lower, model.input_upper
        return np.full(C.shape[1], -np.inf), np.full(C.shape[1], np.inf)

    def _update(self, context, state):
        discrete = state.get_mutable_discrete_state()
        # The scratch state starts as the context's (Drake copies it in):
        # read and updated in place through its vectors (one pybind11 call
        # gives them all).
        groups = discrete.get_data()
        command_group, plan_group, statistics_group, slack_group, \
            fault_group = self._group_numbers
        plan = groups[plan_group].get_value()
        # The fault counters are read and written only when they can
        # change: a fault input wired, or a failed step.
        faults = None
        if self._age_port.HasValue(context) or \
                self._valid_port.HasValue(context):
            faults = groups[fault_group].get_value().copy()
            self._bearing_override = self._handled_bearing(context, plan,
                                                           faults)
        try:
            x0, params, reference = self.read_inputs(context, discrete)
        finally:
            self._bearing_override = None
        warm_state = state.get_mutable_abstract_state(self._warm_start_index)
        warm = warm_state.get_value().next()
        warm_state.set_value(warm)
        forced = self.forced_failure_probability > 0 and \
            self._draw_port.HasValue(context) and \
            self._draw_port.Eval(context)[0] < self.forced_failure_probability
        command, new_plan, solved, iterations = self.step(
            x0, params, reference, plan, warm, forced)
        statistics = groups[statistics_group].get_mutable_value()
        statistics[0] += 1.0
        statistics[3] = iterations
        if solved:
            statistics[2] = 0.0
        else:
            statistics[1] += 1.0
            statistics[2] += 1.0
            consecutive = statistics[2]
            if faults is None:
                faults = groups[fault_group].get_value().copy()
            faults[4] += forced
            faults[5] = max(faults[5], consecutive)
            if consecutive % self.max_consecutive_fallbacks == 0:
                # No cascade on a stale plan: start the next step cold.
                new_plan = np.zeros_like(new_plan)
                warm_state.set_value(WarmStart())
                faults[6] += 1
        if faults is not None:
            groups[fault_group].set_value(faults)
        groups[command_group].set_value(
            self.applied_command(command, discrete))
        groups[plan_group].set_value(new_plan)
        if self.clearance is not None:
            # Far rows: no slack (`ClearanceModel.slack`), without the
            # split; else the rows' arrays as this step's problem made
            # them (no shape checks).
            slack = 0.0 if reference["clearance_far"] else \
                self.model.unchecked_slack(
                    *self.qp.split(new_plan[1:]),
                    reference["clearance_normals"][0],
                    reference["clearance_bounds"])
            slacks = groups[slack_group].get_mutable_value()
            if slack != 0.0 or slacks[0] != 0.0:  # else unchanged
                slacks[1] = max(slacks[1], slack)
                slacks[2] += slack > 1e-6
                slacks[0] = slack

    def statistics(self, context):
        """The `summary.json` entry from this system's `context` (solves,
        failures) and its recorder (step times [s])."""
        solves, failures, _, _ = context.get_discrete_state(
            self._statistics_index).get_value()
        times = np.asarray([] if self.recorder is None
                           else self.recorder.step_times)
        if times.size == 0:
            step = {"median": None, "p95": None, "max": None}
        else:
            step = {"median": float(np.median(times)),
                    "p95": float(np.percentile(times, 95)),
                    "max": float(np.max(times))}
        faults = context.get_discrete_state(self._fault_index).get_value()
        entry = {"solves": int(solves), "failures": int(failures),
                 "solver": self.solver_name, "step_time_s": step,
                 "fault_handling": {key: float(v) if key == "max_message_age"
                                    else int(v) for key, v in
                                    zip(FAULT_HANDLING, faults)}}
        if self.clearance is not None:
            _, largest, steps = context.get_discrete_state(
                self._slack_index).get_value()
            entry["clearance"] = {
                "bodies": list(self.clearance.bodies),
                "min_clearance_m": self.clearance.clearance,
                "slack_max_mps": float(largest),
                "slack_steps": int(steps)}
        return entry
