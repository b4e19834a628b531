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

import numpy as np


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
                            ("max_multiplier", max_multiplier)):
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
        normals, bounds, _ = self.barrier(point, **bodies)
        far = bool(np.all(bounds < -speed_limit))
        bounds = np.tile(bounds, (horizon, 1))
        if self.ramp is not None and velocity is not None:
            now = normals @ velocity
            reach = now[None, :] + self.ramp * step * np.arange(
                1, horizon + 1)[:, None]
            bounds = np.minimum(bounds, np.maximum(reach, now[None, :]))
        return {"clearance_normals": normals[None],
                "clearance_bounds": bounds, "clearance_far": far}

    @staticmethod
    def project(normals, bounds, value, jacobian, metric):
        """`value` (the follower's reference input or velocity) moved, in
        the norm of `metric` (the weights of its tracking term), until the
        point velocity ``jacobian @ value`` meets each condition n_i . q'
        >= b_i (one pass over the rows; exact for one binding row)."""
        value = np.array(value, dtype=float)
        for normal, bound in zip(normals, bounds):
            a = jacobian.T @ normal
            scaled = a / metric
            gap = bound - a @ value
            if gap > 0.0 and a @ scaled > 1e-12:
                value = value + scaled * gap / (a @ scaled)
        return value

    def barrier(self, point, leader_position=None, leader_velocity=None,
                neighbour_states=None):
        """(normals (K, 3), bounds (K,), clearances (K,)) at the point q:
        the conditions n_i . q' >= b_i."""
        normals, bounds, gaps = [], [], []
        for obstacle in self.obstacles:
            distance, normal = obstacle.signed_distance_gradient(point)
            normals.append(normal)
            gaps.append(distance - self.radius)
            bounds.append(0.0)
        moving = []
        if self.leader is not None:
            moving.append((self.leader.radius, leader_position,
                           leader_velocity))
        states = np.zeros((0, 6)) if neighbour_states is None else \
            np.reshape(neighbour_states, (-1, 6))
        for body, state in zip(self.neighbours, states):
            moving.append((body.radius, state[0:3], state[3:6]))
        for radius, position, velocity in moving:
            offset = np.asarray(point, dtype=float) - position
            distance = np.linalg.norm(offset)
            normal = offset / distance if distance > 1e-9 else \
                np.array([0.0, 0.0, 1.0])
            normals.append(normal)
            gaps.append(distance - self.radius - radius)
            bounds.append(float(normal @ velocity))
        normals = np.reshape(normals, (-1, 3))
        gaps = np.asarray(gaps, dtype=float)
        bounds = np.asarray(bounds) - self.rate * (gaps - self.clearance)
        return normals, bounds, gaps


def _slack(normals, bounds, velocity, offsets=0.0):
    """The violation max(0, b + o - n . q') (M, K) of each row at each
    stage (normals (1, K, 3); bounds (M, K), or (1, K) held; offsets o
    (M, K) the multiplier estimates, 0 for the violation itself)."""
    return np.maximum(bounds + offsets - velocity @ normals[0].T, 0.0)


class ClearanceModel:
    """A prediction model with the clearance rows appended to its stage
    residuals (the model's other attributes pass through).

    ``point_velocity(x, u) -> (q' (M, 3), dq'/dx (M, 3, nx), dq'/du (M, 3,
    nu))``, with the structural ``x_columns`` and ``u_columns`` it depends
    on. The reference carries ``clearance_normals`` (K, 3) and
    ``clearance_bounds`` (N, K) from `ClearanceRows.reference`, and
    ``clearance_offsets`` (N, K) from `with_offsets` (absent: zeros).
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

    def __getattr__(self, name):
        return getattr(self._model, name)

    def stage_residuals(self, x, u, ref, jacobians=True):
        r, Jx, Ju = self._model.stage_residuals(x, u, ref, jacobians)
        K, M = self.rows.count, x.shape[0]
        active = None
        if ref.get("clearance_far", False):  # no row can bind
            slack = np.zeros((M, K))
        else:
            normals = ref["clearance_normals"]
            velocity, dx, du = self._point_velocity(x, u)
            slack = _slack(normals, ref["clearance_bounds"], velocity,
                           ref.get("clearance_offsets", 0.0))
            active = slack > 0.0
        r = np.concatenate([r, slack], axis=1)
        if not jacobians:
            return r, Jx, Ju
        if active is not None and active.any():
            Jcx = -np.einsum("kj,mjn->mkn", normals[0], dx) * active[..., None]
            Jcu = -np.einsum("kj,mjn->mkn", normals[0], du) * active[..., None]
        else:  # no row binds (the usual case): zero rows, no products
            Jcx = np.zeros((M, K, x.shape[1]))
            Jcu = np.zeros((M, K, u.shape[1]))
        return (r, np.concatenate([Jx, Jcx], axis=1),
                np.concatenate([Ju, Jcu], axis=1))

    def slack(self, X, U, ref):
        """The largest violation [m/s] over the plan's stages and rows."""
        if ref.get("clearance_far", False):
            return 0.0
        velocity = self._point_velocity(X[:U.shape[0]], U)[0]
        slack = _slack(ref["clearance_normals"], ref["clearance_bounds"],
                       velocity)
        return float(slack.max()) if slack.size else 0.0

    def active_rows(self, X, U, ref):
        """Which rows bind at some stage of the plan (K,) (their residual,
        with the multiplier estimates, is positive): the Jacobians are
        refreshed when this set changes (a row switching on between
        refreshes would have a zero Jacobian)."""
        return np.any(self.offsets(X, U, ref) > 0.0, axis=0)

    def offsets(self, X, U, ref):
        """The multiplier estimates (N, K) [m/s] after an iteration that
        planned (X, U): the residuals max(0, b + o - n . q') at the plan,
        capped at ``rows.max_offset`` (zero where no row can bind)."""
        if ref.get("clearance_far", False):
            return np.zeros((U.shape[0], self.rows.count))
        velocity = self._point_velocity(X[:U.shape[0]], U)[0]
        return np.minimum(_slack(
            ref["clearance_normals"], ref["clearance_bounds"], velocity,
            ref.get("clearance_offsets", 0.0)), self.rows.max_offset)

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
            shifted = np.concatenate([offsets[1:], offsets[-1:]])
        return dict(reference, clearance_offsets=shifted)


def quadrotor_point_velocity(x, u):
    """q' = v, the state's entries 3:6."""
    M, nx = x.shape
    dx = np.zeros((M, 3, nx))
    dx[:, :, 3:6] = np.eye(3)[None]
    return x[:, 3:6], dx, np.zeros((M, 3, u.shape[1]))


def unicycle_point_velocity(look_ahead):
    """q' = v e_theta + l w e_theta_perp of the point l ahead of the axle
    (state [g (3), theta], input [v, w])."""
    def point_velocity(x, u):
        M = x.shape[0]
        c, s = np.cos(x[:, 3]), np.sin(x[:, 3])
        v, w = u[:, 0], u[:, 1]
        velocity = np.stack([v * c - look_ahead * w * s,
                             v * s + look_ahead * w * c,
                             np.zeros(M)], axis=1)
        dx = np.zeros((M, 3, 4))
        dx[:, 0, 3] = -v * s - look_ahead * w * c
        dx[:, 1, 3] = v * c - look_ahead * w * s
        du = np.zeros((M, 3, 2))
        du[:, 0, 0], du[:, 1, 0] = c, s
        du[:, 0, 1], du[:, 1, 1] = -look_ahead * s, look_ahead * c
        return velocity, dx, du
    return point_velocity
