"""Clearance rows of a follower MPC: keep away from obstacles and from the
agents the follower knows of, as soft constraints in the least-squares
cost, exact through an augmented Lagrangian (no change to the QP
backends).

Each body i (an obstacle, the leader, an agent that broadcasts its
position) gives one condition on the velocity of the follower's point q,
a first-order control barrier on its clearance c_i (distance minus radii)::

    n_i . (q' - v_i) >= -alpha (c_i - c_min)

with n_i the unit gradient of the distance at the current q and v_i the
body's velocity (zero for an obstacle; the leader's communicated velocity;
a broadcast velocity), held over the horizon like the leader's signals. It
lets the follower approach at most at rate alpha (c - c_min), and pushes it
away at that rate when c < c_min: the clearance obeys c' >= -alpha (c -
c_min), so it stays above c_min or comes back to it (at alpha = 2/s a gap
of 0.6 m below c_min shrinks to 0.1 m in 0.9 s). The condition is linear
in q', which is linear in the MPC's state or input, at every stage.

Softened by an augmented Lagrangian: each stage adds the residual s_i =
max(0, b_i + o_i - n_i . q'), weighted by ``weight`` w, with o_i = mu_i / w
the stage's multiplier estimate mu_i in m/s (``clearance_offsets`` of the
reference; zero: the plain squared hinge), and the Gauss-Newton Jacobian
-n_i dq'/d(x, u) where it binds, zero where it does not. The QP stays an
unconstrained least squares in these rows (no change to the QP
backends), so it always has a solution. After each real-time iteration
the estimate takes the residual at the new plan, o <- min(o_max, max(0,
b + o - n . q')) (mu <- max(0, mu + w (b - n . q')), the method of
multipliers), and shifts by one stage with the plan (`FollowerMpc.step`).
Where the condition can hold, the estimate converges to the condition's
multiplier and the violation to zero: the penalty is exact (a squared
hinge alone, o = 0, gives up a fraction about W_v / (W_v + w) of the
demanded velocity change against a tracking weight W_v: 1.6 % for the
quadrotor's 16500 at 1e6; the estimate takes that back at the same rate
per step). Where it cannot (an obstacle on the formation point, two
bodies pushing from both sides), the estimate stops at o_max = mu_max / w
(``max_multiplier`` mu_max): then the rows act as an exact L1 penalty of
weight mu_max plus the hinge, the violation stays bounded and is used, and
the run goes on. The violation left at the plan, max(0, b - n . q') (m/s),
is what `slack` returns and the follower reports.

q is the follower's own position (its own state estimate: odometry) for a
quadrotor and, for a unicycle, the point ``look_ahead`` ahead of its axle
(q' = v e_theta + l w e_theta_perp involves both commands, so the barrier
can turn the robot around an obstacle instead of only braking in front
of it); its radius then grows by ``look_ahead``.
"""

import dataclasses
import math

import numpy as np
from numba import njit

from bearing_formation.systems.mpc.kernels import shifted_rows, stage


@dataclasses.dataclass(frozen=True)
class KnownBody:
    """A moving body a follower keeps clear of (the leader or a
    broadcasting agent): its name and radius."""

    name: str
    radius: float


class ClearanceRows:
    """The clearance conditions of one follower (configuration only).

    ``obstacles``: `ObstacleSpec`s (exact signed distances); ``radius``:
    the follower's own; ``clearance``: c_min [m]; ``rate``: alpha [1/s];
    ``weight``: of the squared residual; ``max_multiplier``: mu_max, the
    cap of the multiplier estimates (0: the plain squared hinge, not
    exact); ``leader``: a `KnownBody` (positions from the bearing and d,
    velocity from the message) or None; ``neighbours``: `KnownBody`s whose
    position and velocity arrive on the follower's ``neighbour_states``
    input.
    """

    #: Margin on a follower's speed bound for `clearance_far`: the plan's
    #: speeds are predictions, not measurements.
    SPEED_MARGIN = 1.5

    def __init__(self, obstacles=(), radius=0.3, clearance=0.1, rate=2.0,
                 weight=1.0e6, leader=None, neighbours=(), look_ahead=0.0,
                 ramp=None, max_multiplier=1.0e6):
        for name, value in (("radius", radius), ("rate", rate),
                            ("weight", weight)):
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"clearance {name} must be positive and "
                                 f"finite, got {value!r}")
        if not np.isfinite(clearance) or clearance < 0:
            raise ValueError(f"clearance must be non-negative, got "
                             f"{clearance!r}")
        for name, value in (("look_ahead", look_ahead),
                            ("max_multiplier", max_multiplier),
                            ("ramp", 0.0 if ramp is None else ramp)):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"clearance {name} must be non-negative "
                                 f"and finite, got {value!r}")
        self.obstacles = tuple(obstacles)
        self.radius = float(radius) + float(look_ahead)
        self.clearance = float(clearance)
        self.rate = float(rate)
        self.weight = float(weight)
        self.leader = leader
        self.neighbours = tuple(neighbours)
        self.look_ahead = float(look_ahead)
        #: Cap o_max [m/s] of the multiplier estimates over the weight.
        self.max_offset = float(max_multiplier) / self.weight
        self.ramp = None if ramp is None else float(ramp)
        self.bodies = tuple(o.name for o in self.obstacles) + (
            (leader.name,) if leader is not None else ()) + tuple(
            n.name for n in self.neighbours)
        self.count = len(self.bodies)
        #: Radii of the moving bodies (the leader, then the neighbours).
        self.body_radii = np.array([body.radius for body in (
            (leader,) if leader is not None else ()) + self.neighbours],
            dtype=float)

    def reference(self, horizon, step, point, velocity=None,
                  speed_limit=np.inf, **bodies):
        """The reference entries ``clearance_normals`` (1, K, 3),
        ``clearance_bounds`` (horizon, K) and ``clearance_far`` at the
        point q moving at `velocity`: with ``ramp`` [m/s^2] set (a
        quadrotor, whose velocity is a state), a bound above n . q'_now is
        reached at that acceleration along the horizon, so that no stage
        asks for a jump the dynamics cannot make. `speed_limit` [m/s]
        bounds |q'| over the plan: when every bound lies below -speed_limit
        no row can bind at any stage (|n . q'| <= |q'|), and
        ``clearance_far`` lets the model skip the rows (zero residuals and
        Jacobians, exactly what they would be)."""
        ramp = self.ramp is not None and velocity is not None
        normals, bounds, far = _reference(
            *self._barrier_arguments(point, **bodies),
            _ZERO3 if velocity is None else _vector(velocity),
            self.ramp if ramp else -1.0, step, horizon, speed_limit)
        return {"clearance_normals": normals[None],
                "clearance_bounds": bounds, "clearance_far": far}

    @staticmethod
    def project(normals, bounds, value, jacobian, metric):
        """`value` (the follower's reference input or velocity) moved, in
        the norm of `metric` (the weights of its tracking term), until the
        point velocity ``jacobian @ value`` meets each condition n_i . q'
        >= b_i (one pass over the rows; exact for one binding row)."""
        return _project(np.asarray(normals, dtype=float),
                        np.asarray(bounds, dtype=float),
                        np.array(value, dtype=float),
                        np.asarray(jacobian, dtype=float),
                        ClearanceRows.metric(metric))

    @staticmethod
    def metric(weights):
        """`project`'s metric from the tracking `weights`."""
        metric = np.asarray(weights, dtype=float)
        # A zero weight leaves its entry free: the move goes along it (the
        # limit of a vanishing weight), not a division by zero.
        return np.maximum(metric, 1e-9 * max(float(metric.max(initial=0.0)),
                                             1.0))

    def barrier(self, point, leader_position=None, leader_velocity=None,
                neighbour_states=None):
        """(normals (K, 3), bounds (K,), clearances (K,)) at the point q:
        the conditions n_i . q' >= b_i."""
        return _barrier(*self._barrier_arguments(point, leader_position,
                                                 leader_velocity,
                                                 neighbour_states))

    def obstacle_rows(self, point):
        """(normals (F, 3), gaps (F,)) of the obstacles at the point q (a
        float array): their signed distances' gradients, and the distances
        less ``radius``."""
        fixed = [obstacle.signed_distance_gradient(point)
                 for obstacle in self.obstacles]
        return (np.array([n for _, n in fixed], dtype=float),
                np.array([d - self.radius for d, _ in fixed]))

    def _barrier_arguments(self, point, leader_position=None,
                           leader_velocity=None, neighbour_states=None):
        point = _vector(point)
        fixed_normals, fixed_gaps = self.obstacle_rows(point) \
            if self.obstacles else (_NO_NORMALS, _NO_VALUES)
        if self.leader is None:
            leader_position = leader_velocity = _NO_VALUES
        elif np.shape(leader_position) != (3,) or \
                np.shape(leader_velocity) != (3,):
            raise ValueError(
                f"clearance rows of a follower with a leader need its "
                f"position and velocity (3 entries each), got "
                f"{leader_position!r} and {leader_velocity!r}")
        if not self.neighbours or neighbour_states is None:
            neighbour_states = _NO_VALUES
        return (point, fixed_normals, fixed_gaps, _vector(leader_position),
                _vector(leader_velocity), _vector(neighbour_states).ravel(),
                self.radius, self.body_radii, self.clearance, self.rate)


_ZERO3 = np.zeros(3)
_NO_VALUES = np.zeros(0)
_NO_NORMALS = np.zeros((0, 3))


def _vector(values):
    return np.asarray(values, dtype=float)


@njit(cache=True)
def _barrier(point, fixed_normals, fixed_gaps, leader_position,
             leader_velocity, neighbour_states, radius, radii, clearance,
             rate):
    """`ClearanceRows.barrier` compiled: the obstacles' rows (their
    normals and gaps given), then the leader's (empty position: none) and
    one per neighbour ([p, v] each in `neighbour_states`); the bodies'
    radii in `radii`, the follower's `radius`."""
    F = fixed_normals.shape[0]
    leaders = 1 if leader_position.shape[0] == 3 else 0
    M = leaders + min(neighbour_states.shape[0] // 6,
                      radii.shape[0] - leaders)
    normals = np.empty((F + M, 3))
    gaps = np.empty(F + M)
    bounds = np.zeros(F + M)
    for i in range(F):
        normals[i] = fixed_normals[i]
        gaps[i] = fixed_gaps[i]
    moving = np.empty((M, 6))
    if leaders:
        moving[0, 0:3] = leader_position
        moving[0, 3:6] = leader_velocity
    for j in range(leaders, M):
        moving[j] = neighbour_states[6 * (j - leaders):6 * (j - leaders + 1)]
    for j in range(M):
        i = F + j
        ox = point[0] - moving[j, 0]
        oy = point[1] - moving[j, 1]
        oz = point[2] - moving[j, 2]
        distance = math.sqrt(ox * ox + oy * oy + oz * oz)
        if distance > 1e-9:
            normals[i, 0] = ox / distance
            normals[i, 1] = oy / distance
            normals[i, 2] = oz / distance
        else:
            normals[i, 0], normals[i, 1], normals[i, 2] = 0.0, 0.0, 1.0
        gaps[i] = distance - radius - radii[j]
        bounds[i] = normals[i, 0] * moving[j, 3] + \
            normals[i, 1] * moving[j, 4] + normals[i, 2] * moving[j, 5]
    for i in range(F + M):
        bounds[i] -= rate * (gaps[i] - clearance)
    return normals, bounds, gaps


@njit(cache=True)
def _reference(point, fixed_normals, fixed_gaps, leader_position,
               leader_velocity, neighbour_states, radius, radii, clearance,
               rate, velocity, ramp, step, horizon, speed_limit):
    """`ClearanceRows.reference` compiled: (normals, bounds over the
    horizon, far)."""
    normals, bounds, _ = _barrier(
        point, fixed_normals, fixed_gaps, leader_position, leader_velocity,
        neighbour_states, radius, radii, clearance, rate)
    far = True
    for i in range(bounds.shape[0]):
        far = far and bounds[i] < -speed_limit
    return normals, _horizon_bounds(normals, bounds, velocity, ramp, step,
                                    horizon), far


@njit(cache=True)
def _horizon_bounds(normals, bounds, velocity, ramp, step, horizon):
    """The bounds held over the horizon (horizon, K); with ``ramp`` >= 0
    those above n . `velocity` reached at that acceleration."""
    K = bounds.shape[0]
    out = np.empty((horizon, K))
    for i in range(K):
        now = normals[i, 0] * velocity[0] + normals[i, 1] * velocity[1] + \
            normals[i, 2] * velocity[2]
        rise = ramp * step
        for k in range(horizon):
            if ramp < 0.0:
                out[k, i] = bounds[i]
            else:
                out[k, i] = min(bounds[i], max(now + rise * (k + 1), now))
    return out


@njit(cache=True)
def _project(normals, bounds, value, jacobian, metric):
    """`ClearanceRows.project` compiled (`value` is the caller's copy)."""
    n = value.shape[0]
    a, scaled = np.empty(n), np.empty(n)
    for i in range(normals.shape[0]):
        along, curvature = 0.0, 0.0
        for c in range(n):
            a[c] = jacobian[0, c] * normals[i, 0] + \
                jacobian[1, c] * normals[i, 1] + \
                jacobian[2, c] * normals[i, 2]
            scaled[c] = a[c] / metric[c]
            along += a[c] * value[c]
            curvature += a[c] * scaled[c]
        gap = bounds[i] - along
        if gap > 0.0 and curvature > 1e-12:
            for c in range(n):
                value[c] += scaled[c] * gap / curvature
    return value


@njit(cache=True)
def _row_slack(normals, bounds, offsets, velocity, k, i):
    """max(0, b + o - n . q') of row i at stage k (bounds and offsets per
    stage or held)."""
    value = stage(bounds, k)[i] + stage(offsets, k)[i] - (
        normals[i, 0] * velocity[k, 0] + normals[i, 1] * velocity[k, 1] +
        normals[i, 2] * velocity[k, 2])
    return max(value, 0.0)


@njit(cache=True)
def _compiled_slack(normals, bounds, velocity, offsets, cap):
    """The violation min(cap, max(0, b + o - n . q')) (M, K) of each row at
    each stage (normals (K, 3); bounds and offsets o, the multiplier
    estimates, (M, K) or (1, K) held)."""
    M, K = velocity.shape[0], normals.shape[0]
    out = np.empty((M, K))
    for k in range(M):
        for i in range(K):
            out[k, i] = min(_row_slack(normals, bounds, offsets, velocity, k,
                                       i), cap)
    return out


@njit(cache=True)
def _largest_slack(normals, bounds, velocity):
    """The largest max(0, b - n . q') over the stages and rows (0 without
    rows): `_compiled_slack`'s maximum with no estimates, without its
    array (the followers' `_update` asks every step)."""
    zero = np.zeros((1, normals.shape[0]))
    largest = 0.0
    for k in range(velocity.shape[0]):
        for i in range(normals.shape[0]):
            largest = max(largest, _row_slack(normals, bounds, zero,
                                              velocity, k, i))
    return largest


@njit(cache=True)
def _binding_rows(normals, bounds, velocity, offsets, cap):
    """Whether min(cap, max(0, b + o - n . q')) > 0 at some stage, per row
    (K,)."""
    M, K = velocity.shape[0], normals.shape[0]
    out = np.zeros(K, dtype=np.bool_)
    for i in range(K):
        for k in range(M):
            if min(_row_slack(normals, bounds, offsets, velocity, k, i),
                   cap) > 0.0:
                out[i] = True
                break
    return out


@njit(cache=True)
def _fill_rows(r, Jx, Ju, velocity, dx, du, normals, bounds, offsets,
               jacobians):
    """Writes the K clearance rows, the last of the model's (r, Jx, Ju)
    (its Jacobians zero there): the residuals s = max(0, b + o - n . q')
    and, where s > 0, the Jacobians -n . dq'/d(x, u)."""
    M = r.shape[0]
    K = normals.shape[0]
    nr = r.shape[1] - K
    for k in range(M):
        for i in range(K):
            r[k, nr + i] = _row_slack(normals, bounds, offsets, velocity, k,
                                      i)
    if not jacobians:
        return
    nx, nu = Jx.shape[2], Ju.shape[2]
    for k in range(M):
        for i in range(K):
            if not r[k, nr + i] > 0.0:
                continue
            for n in range(nx):
                Jx[k, nr + i, n] = -(normals[i, 0] * dx[k, 0, n] +
                                     normals[i, 1] * dx[k, 1, n] +
                                     normals[i, 2] * dx[k, 2, n])
            for n in range(nu):
                Ju[k, nr + i, n] = -(normals[i, 0] * du[k, 0, n] +
                                     normals[i, 1] * du[k, 1, n] +
                                     normals[i, 2] * du[k, 2, n])


#: `_fill_rows`' point Jacobians when it writes no Jacobians.
_NO_JACOBIANS = np.zeros((0, 3, 0))


class ClearanceModel:
    """A prediction model with the clearance rows appended to its stage
    residuals (the model's other attributes pass through; those a step
    uses are copied at construction, so wrap the model once it is set up;
    ``plan_residuals`` is wrapped, with the rows, or None when the model
    has none, decided at construction too).
    The model's ``stage_residuals`` takes ``extra_rows``: rows it leaves
    for these (see `MultipleShootingQp`'s model protocol).

    ``point_velocity(x, u, jacobians=True) -> (q' (M, 3), dq'/dx (M, 3,
    nx), dq'/du (M, 3, nu))`` (None for both without `jacobians`), with
    the structural ``x_columns`` and ``u_columns`` it depends on. The
    reference carries ``clearance_normals`` (1, K, 3) and
    ``clearance_bounds`` (N, K) or (1, K) held from
    `ClearanceRows.reference`, and ``clearance_offsets`` (N, K) or (1, K)
    from `with_offsets` (absent: zeros). A shape that does not fit raises
    a ValueError (the kernels index unchecked).
    """

    def __init__(self, model, rows, point_velocity, x_columns, u_columns):
        self._model = model
        self.rows = rows
        self._point_velocity = point_velocity
        K = rows.count
        self.nr = model.nr + K
        rx = np.zeros((K, model.nx), dtype=bool)
        rx[:, x_columns] = True
        ru = np.zeros((K, model.nu), dtype=bool)
        ru[:, u_columns] = True
        self.residual_x_pattern = np.vstack([model.residual_x_pattern, rx])
        self.residual_u_pattern = np.vstack([model.residual_u_pattern, ru])
        # What every MPC step asks for, found without `__getattr__` (0.5 us
        # a lookup).
        for name in ("nx", "nu", "nr_terminal", "rk4", "terminal_residuals"):
            setattr(self, name, getattr(model, name))
        # A step on kept Jacobians in one call when the model has one (None:
        # the QP calls rk4 and the residuals one by one).
        self.plan_residuals = self._plan_residuals if getattr(
            model, "plan_residuals", None) is not None else None
        self._load()

    def _load(self):
        """Calls the rows' kernels once, with the argument types of a run:
        a first call costs 3-4 ms (compiling or loading numba's cache),
        which would otherwise land in the step where the rows first come
        near."""
        K, nx, nu = self.rows.count, self.nx, self.nu
        if K == 0:
            return
        X, U = np.zeros((2, nx)), np.zeros((1, nu))
        ref = {"clearance_normals": np.zeros((1, K, 3)),
               "clearance_bounds": np.zeros((1, K))}
        normals, bounds, offsets = self._rows(ref, 1)
        velocity, dx, du = self._point_velocity(X[:1], U)
        for stages in (1, 0):  # with and without the Jacobians
            _fill_rows(np.zeros((1, self.nr)),
                       np.zeros((stages, self.nr, nx)),
                       np.zeros((stages, self.nr, nu)), _vector(velocity),
                       _vector(dx), _vector(du), normals, bounds, offsets,
                       stages == 1)
        self.active_rows(X, U, ref)
        self.offsets(X, U, ref)
        self.slack(X, U, ref)

    def __getattr__(self, name):
        return getattr(self._model, name)

    def stage_residuals(self, x, u, ref, jacobians=True):
        r, Jx, Ju = self._model.stage_residuals(x, u, ref, jacobians,
                                                extra_rows=self.rows.count)
        self._fill(x, u, ref, r, Jx, Ju, jacobians)
        return r, Jx, Ju

    def _fill(self, x, u, ref, r, Jx, Ju, jacobians):
        """Writes the rows, the last of (r, Jx, Ju)."""
        K = self.rows.count
        if ref.get("clearance_far", False):
            # No row can bind: zero rows (their Jacobians are zeros). Not
            # the kernel: its empty arguments would be a second signature,
            # compiled when a quadrotor first gets far mid-run.
            r[:, r.shape[1] - K:] = 0.0
        else:
            normals, bounds, offsets = self._rows(ref, x.shape[0])
            velocity, dx, du = self._point_velocity(x, u, jacobians)
            if not jacobians:  # (the kernel reads them only with)
                dx, du = _NO_JACOBIANS, _NO_JACOBIANS
            _fill_rows(r, Jx, Ju, _vector(velocity), _vector(dx),
                       _vector(du), normals, bounds, offsets, jacobians)

    def _plan_residuals(self, X, U, p, ref, h):
        """The model's ``plan_residuals`` with the rows filled, as
        `stage_residuals` fills them without Jacobians."""
        x_next, r, rN = self._model.plan_residuals(
            X, U, p, ref, h, extra_rows=self.rows.count)
        self._fill(X[:U.shape[0]], U, ref, r, _NO_JACOBIANS, _NO_JACOBIANS,
                   False)
        return x_next, r, rN

    def _rows(self, ref, stages):
        """(normals (K, 3), bounds, offsets (stages or 1, K)) of the
        reference (offsets: zeros held when absent), shapes checked."""
        K = self.rows.count
        normals = _vector(ref["clearance_normals"])
        if normals.shape != (1, K, 3):
            raise ValueError(f"clearance_normals must have shape (1, {K}, "
                             f"3), got {normals.shape}")
        bounds = _vector(ref["clearance_bounds"])
        offsets = ref.get("clearance_offsets")
        offsets = np.zeros((1, K)) if offsets is None else _vector(offsets)
        for key, value in (("clearance_bounds", bounds),
                           ("clearance_offsets", offsets)):
            if value.ndim != 2 or value.shape[0] not in (1, stages) or \
                    value.shape[1] != K:
                raise ValueError(f"{key} must have shape ({stages}, {K}) "
                                 f"or (1, {K}), got {value.shape}")
        return normals[0], bounds, offsets

    def slack(self, X, U, ref):
        """The largest violation [m/s] over the plan's stages and rows."""
        if ref.get("clearance_far", False):
            return 0.0
        normals, bounds, _ = self._rows(ref, U.shape[0])
        return self.unchecked_slack(X, U, normals, bounds)

    def unchecked_slack(self, X, U, normals, bounds):
        """`slack` from the rows' normals (K, 3) and bounds (N or 1, K),
        their shapes not checked (a follower's `_update`, on the arrays
        its own problem made: the checks cost 2 us a step)."""
        velocity = self._point_velocity(X[:U.shape[0]], U, False)[0]
        return _largest_slack(normals, bounds, _vector(velocity))

    def active_rows(self, X, U, ref):
        """Which rows bind at some stage of the plan (K,) (their residual,
        with the multiplier estimates, is positive): the Jacobians are
        refreshed when this set changes (a row switching on between
        refreshes would have a zero Jacobian)."""
        if ref.get("clearance_far", False):
            return np.zeros(self.rows.count, dtype=bool)
        normals, bounds, offsets = self._rows(ref, U.shape[0])
        velocity = self._point_velocity(X[:U.shape[0]], U, False)[0]
        return _binding_rows(normals, bounds, _vector(velocity), offsets,
                             self.rows.max_offset)

    def offsets(self, X, U, ref):
        """The multiplier estimates (N, K) [m/s] after an iteration that
        planned (X, U): the residuals max(0, b + o - n . q') at the plan,
        capped at ``rows.max_offset`` (zero where no row can bind)."""
        if ref.get("clearance_far", False):
            return np.zeros((U.shape[0], self.rows.count))
        normals, bounds, offsets = self._rows(ref, U.shape[0])
        velocity = self._point_velocity(X[:U.shape[0]], U, False)[0]
        return _compiled_slack(normals, bounds, _vector(velocity), offsets,
                               self.rows.max_offset)

    def with_offsets(self, reference, offsets):
        """`reference` with the estimates `offsets` (N, K) of the last
        iteration shifted by one stage, the last repeated, as
        ``clearance_offsets`` (zeros for None, a cold start, and where no
        row can bind: their multipliers are zero, and the skip stays
        exact)."""
        if offsets is None or reference.get("clearance_far", False):
            shifted = np.zeros((len(reference["clearance_bounds"]),
                                self.rows.count))
        else:
            shifted = shifted_rows(offsets)
        return dict(reference, clearance_offsets=shifted)


def quadrotor_point_velocity(x, u, jacobians=True):
    """q' = v, the state's entries 3:6 (without `jacobians`, q' alone)."""
    if not jacobians:
        return x[:, 3:6], None, None
    return (x[:, 3:6], *_selection_jacobians(x.shape[0], x.shape[1],
                                             u.shape[1], 3))


@njit(cache=True)
def _selection_jacobians(M, nx, nu, first):
    """d/d(x, u) (M, 3, nx), (M, 3, nu) of the state's entries first ..
    first + 2."""
    dx = np.zeros((M, 3, nx))
    for k in range(M):
        for i in range(3):
            dx[k, i, first + i] = 1.0
    return dx, np.zeros((M, 3, nu))


def unicycle_point_velocity(look_ahead):
    """q' = v e_theta + l w e_theta_perp of the point l ahead of the axle
    (state [g (3), theta], input [v, w])."""
    look_ahead = float(look_ahead)

    def point_velocity(x, u, jacobians=True):
        x = np.ascontiguousarray(x, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        if not jacobians:  # (one array returned instead of three)
            return _unicycle_velocity(x, u, look_ahead), None, None
        return _unicycle_point_velocity(x, u, look_ahead, True)
    return point_velocity


@njit(cache=True)
def _unicycle_velocity(x, u, look_ahead):
    """q' of `_unicycle_point_velocity` alone."""
    return _unicycle_point_velocity(x, u, look_ahead, False)[0]


@njit(cache=True)
def _unicycle_point_velocity(x, u, look_ahead, jacobians):
    """`unicycle_point_velocity` compiled: (q' (M, 3), dq'/dx (M, 3, 4),
    dq'/du (M, 3, 2)), the last two without stages without
    ``jacobians``."""
    M = x.shape[0]
    K = M if jacobians else 0
    velocity = np.zeros((M, 3))
    dx, du = np.zeros((K, 3, 4)), np.zeros((K, 3, 2))
    for k in range(M):
        c, s = np.cos(x[k, 3]), np.sin(x[k, 3])
        v, w = u[k, 0], u[k, 1]
        velocity[k, 0] = v * c - look_ahead * w * s
        velocity[k, 1] = v * s + look_ahead * w * c
        if jacobians:
            dx[k, 0, 3] = -v * s - look_ahead * w * c
            dx[k, 1, 3] = v * c - look_ahead * w * s
            du[k, 0, 0], du[k, 1, 0] = c, s
            du[k, 0, 1], du[k, 1, 1] = -look_ahead * s, look_ahead * c
    return velocity, dx, du
