"""Ground follower MPC for a unicycle (Sec. 5.2-5.3, App. D, SPEC 4.2).

The thesis modelled the UGV as a holonomic 3-D point and zeroed z
afterwards. Here the follower is a unicycle: the MPC predicts the bearing
rate together with the unicycle's own heading, its inputs are the unicycle
commands (v, w), and the wheel-speed limits are linear constraints of the
QP (|v +- w d / 2| <= r w_max).

Adaptation of the thesis' cost (Eq. 5.38-5.47) to what a unicycle can do
(weights named as in the thesis, entries ours, see the README):

* ``L``: the bearing error g* - g in the follower's own frame (3), as the
  thesis;
* ``M``: velocity matching, as the leader's planar velocity minus the
  unicycle's v [cos theta, sin theta] (2) and the rate of the leader's
  course minus w (1); a unicycle has no vertical velocity to match;
* ``K``: the bearing of the edge seen in the leader's frame (3): the
  follower's bearing rotated by the relative heading, s Rz(theta - chi) g,
  with chi the leader's course (direction of its communicated velocity, or
  its heading when it stands still). For an undirected edge (App. D) this
  is the leader's own bearing to the follower, g_12 = -Rz(theta - chi) g
  (s = -1), against its desired value; for a directed edge it is g itself
  in the leader's frame (s = +1) against g*. Turning on the spot leaves
  this term unchanged, so it can only be reduced by moving: with the short
  horizon (80 ms) the own-frame term alone is cheapest to reduce by
  turning, which leaves the follower heading away from the leader's course
  where it cannot keep up;
* ``heading``: the heading against the direction of the velocity to match
  (1);
* ``N``: terminal own-frame bearing error (3) and ``KN`` terminal
  leader-frame bearing error (3).

The velocity to match is the leader's plus k times the planar offset to the
formation point, computed from the bearing and d (``bearing_velocity_gain``
k, see `UnicycleFollowerMpc.problem`): over an 80-ms horizon a unicycle
cannot see that turning first and driving after would fix the bearing, so
the direction to drive is given to it.

The velocity residual is nonlinear in (theta, v): Gauss-Newton linearises
it every step like the dynamics.
"""

import numpy as np
from numba import njit

from bearing_formation.systems.bearing import normalized_desired_bearing, rotation_z
from bearing_formation.systems.checks import require_positive
from bearing_formation.systems.mpc.follower import FollowerMpc, diagonal_weights
from bearing_formation.systems.mpc.kernels import stage, stage_arrays
from bearing_formation.systems.mpc.leader_estimate import LeaderVelocityFusion
from bearing_formation.systems.tracking import wrap_angle
from bearing_formation.systems.unicycle import UnicycleParams

MESSAGE_SIZE = 5  # leader v (3, world), heading rate, heading

THESIS_WEIGHTS = {
    "L": [1000.0] * 3,
    "M": [0.001, 0.001, 100000.0],  # v_x, v_y, heading rate (Eq. 5.47's M)
    "K": [0.0] * 3,
    "heading": [0.0],
    "N": [1000.0] * 3,
    "KN": [0.0] * 3,
}

TUNED_WEIGHTS = {
    "L": [0.0] * 3,
    "M": [500.0, 500.0, 0.5],
    "K": [1000.0] * 3,
    "heading": [50.0],
    "N": [0.0] * 3,
    "KN": [2.0e5] * 3,
}


@njit(cache=True)
def _dynamics(x, u, leader_velocity, distance):
    """The prediction model's right-hand side, per stage (compiled)."""
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        g0, g1, g2 = x[k, 0], x[k, 1], x[k, 2]
        c, s = np.cos(x[k, 3]), np.sin(x[k, 3])
        v, w, d = u[k, 0], u[k, 1], stage(distance, k)
        vl = stage(leader_velocity, k)
        # a = (Rz(theta)^T v_l - v e_x) / d
        a0 = (c * vl[0] + s * vl[1] - v) / d
        a1 = (-s * vl[0] + c * vl[1]) / d
        a2 = vl[2] / d
        ga = g0 * a0 + g1 * a1 + g2 * a2
        out[k, 0] = a0 - g0 * ga + w * g1
        out[k, 1] = a1 - g1 * ga - w * g0
        out[k, 2] = a2 - g2 * ga
        out[k, 3] = w
    return out


@njit(cache=True)
def _dynamics_jacobians(x, u, leader_velocity, distance):
    """(A, B) = d f / d(x, u) of `_dynamics`, per stage (compiled)."""
    M = x.shape[0]
    A = np.zeros((M, 4, 4))
    B = np.zeros((M, 4, 2))
    for k in range(M):
        g = x[k, 0:3]
        c, s = np.cos(x[k, 3]), np.sin(x[k, 3])
        v, w, d = u[k, 0], u[k, 1], stage(distance, k)
        vl = stage(leader_velocity, k)
        b0 = c * vl[0] + s * vl[1]
        b1 = -s * vl[0] + c * vl[1]
        a = np.array([(b0 - v) / d, b1 / d, vl[2] / d])
        ga = g[0] * a[0] + g[1] * a[1] + g[2] * a[2]
        da_dtheta = np.array([b1 / d, -b0 / d, 0.0])
        Sg = np.array([-g[1], g[0], 0.0])
        for i in range(3):
            total = 0.0
            for j in range(3):
                A[k, i, j] = -g[i] * a[j]
                P_ij = (1.0 if i == j else 0.0) - g[i] * g[j]
                total += P_ij * da_dtheta[j]
            A[k, i, i] -= ga
            A[k, i, 3] = total
            B[k, i, 0] = -((1.0 if i == 0 else 0.0) - g[i] * g[0]) / d
            B[k, i, 1] = -Sg[i]
        A[k, 0, 1] += w
        A[k, 1, 0] -= w
        B[k, 3, 1] = 1.0
    return A, B


@njit(cache=True)
def _stage_residuals(x, u, velocity_reference, leader_heading, bearing,
                     leader_rate, reverse_bearing, heading_reference, sign):
    """(r, Jx, Ju) of the stage cost, per stage (compiled): [g* - g (3),
    velocity mismatch (2), course rate - w, leader-frame bearing error (3),
    heading error]."""
    M = x.shape[0]
    r = np.empty((M, 10))
    Jx = np.zeros((M, 10, 4))
    Ju = np.zeros((M, 10, 2))
    for k in range(M):
        g0, g1, g2, theta = x[k, 0], x[k, 1], x[k, 2], x[k, 3]
        v, w = u[k, 0], u[k, 1]
        c, s = np.cos(theta), np.sin(theta)
        g_star, v_ref = stage(bearing, k), stage(velocity_reference, k)
        g12_star = stage(reverse_bearing, k)
        # s Rz(theta - chi) g: the edge's bearing in the leader's frame.
        cp = np.cos(theta - stage(leader_heading, k))
        sp = np.sin(theta - stage(leader_heading, k))
        b0 = sign * (cp * g0 - sp * g1)
        b1 = sign * (sp * g0 + cp * g1)
        b2 = sign * g2
        r[k, 0] = g_star[0] - g0
        r[k, 1] = g_star[1] - g1
        r[k, 2] = g_star[2] - g2
        r[k, 3] = v_ref[0] - v * c
        r[k, 4] = v_ref[1] - v * s
        r[k, 5] = stage(leader_rate, k) - w
        r[k, 6] = g12_star[0] - b0
        r[k, 7] = g12_star[1] - b1
        r[k, 8] = g12_star[2] - b2
        error = stage(heading_reference, k) - theta  # wrapped to (-pi, pi]
        r[k, 9] = np.pi - np.mod(np.pi - error, 2.0 * np.pi)
        Jx[k, 0, 0] = Jx[k, 1, 1] = Jx[k, 2, 2] = -1.0
        Jx[k, 3, 3], Jx[k, 4, 3] = v * s, -v * c
        Ju[k, 3, 0], Ju[k, 4, 0] = -c, -s
        Ju[k, 5, 1] = -1.0
        Jx[k, 6, 0], Jx[k, 6, 1] = -sign * cp, sign * sp
        Jx[k, 7, 0], Jx[k, 7, 1] = -sign * sp, -sign * cp
        Jx[k, 8, 2] = -sign
        Jx[k, 6, 3], Jx[k, 7, 3] = b1, -b0  # -S_Z (s R g)
        Jx[k, 9, 3] = -1.0
    return r, Jx, Ju


class UnicycleFollowerModel:
    """Prediction model: bearing rate of a unicycle follower + its heading.

    x = [g (3), theta], u = [v, w]; parameters ``leader_velocity`` (3,
    world) and ``distance`` (1)::

        g'     = P (Rz(theta)^T v_l - v e_x) / d - w S g
        theta' = w
    """

    nx, nu = 4, 2
    nr, nr_terminal = 10, 6

    def __init__(self, params=None, leader_frame_sign=1.0):
        self.params = (params or UnicycleParams()).validate()
        self.leader_frame_sign = float(leader_frame_sign)
        self.input_matrix = self.params.command_to_wheel_speeds()
        limit = self.params.wheel_speed_limit
        self.input_lower = np.full(2, -limit)
        self.input_upper = np.full(2, limit)
        self.A_pattern = np.array([[1, 1, 1, 1]] * 3 + [[0, 0, 0, 0]],
                                  dtype=bool)
        self.B_pattern = np.array([[1, 1]] * 3 + [[0, 1]], dtype=bool)
        rx = np.zeros((10, 4), dtype=bool)
        rx[0:3, 0:3] = np.eye(3, dtype=bool)
        rx[3:5, 3] = True
        rx[6:9, 0:4] = True
        rx[9, 3] = True
        self.residual_x_pattern = rx
        ru = np.zeros((10, 2), dtype=bool)
        ru[3:5, 0] = True
        ru[5, 1] = True
        self.residual_u_pattern = ru
        tx = np.zeros((6, 4), dtype=bool)
        tx[0:3, 0:3] = np.eye(3, dtype=bool)
        tx[3:6, :] = True
        self.terminal_x_pattern = tx

    def dynamics(self, x, u, p):
        return _dynamics(*stage_arrays(x, u, p))

    def dynamics_jacobians(self, x, u, p):
        return _dynamics_jacobians(*stage_arrays(x, u, p))

    def stage_residuals(self, x, u, ref):
        def values(key):
            return np.ascontiguousarray(ref[key], dtype=float)
        return _stage_residuals(
            np.ascontiguousarray(x, dtype=float),
            np.ascontiguousarray(u, dtype=float),
            values("velocity_reference"), values("leader_heading")[:, 0],
            values("bearing"), values("leader_rate")[:, 0],
            values("reverse_bearing"), values("heading_reference")[:, 0],
            self.leader_frame_sign)

    def terminal_residuals(self, x, ref):
        """[g* - g, leader-frame bearing error]: those rows of the stage
        residuals, with the leader's heading at the end of the horizon."""
        r, Jx, _ = self.stage_residuals(
            x[None], np.zeros((1, 2)),
            dict(ref, leader_heading=ref["leader_heading_terminal"][None]))
        rows = [0, 1, 2, 6, 7, 8]
        return r[0, rows], Jx[0, rows]


class UnicycleFollowerMpc(FollowerMpc):
    """Bearing-only follower MPC for a unicycle (SPEC 4.2). Float only.

    .. pydrake_system::

        name: UnicycleFollowerMpc
        input_ports:
        - follower_pose
        - bearing
        - leader_message
        - distance
        output_ports:
        - command

    ``follower_pose = [x, y, z, theta]`` (the position only to see where
    the leader is, with ``leader_velocity_noise``);
    ``bearing`` the measured g to the leader in the follower's heading
    frame; ``leader_message = [v (3, world), heading rate, heading]``;
    ``distance`` the d the prediction uses. ``command = [v, w]`` (feeds the
    unicycle's wheel chain). The leader velocity is low-pass filtered
    (``leader_velocity_filter`` [s]) before use or, given the noise of the
    link (``leader_velocity_noise``, sigma per axis [m/s]), fused with the
    leader position the follower sees, trusted to
    ``leader_position_sigma`` [m] (see `update_extra_state`). ``reverse_desired_bearing`` (the leader's
    bearing to the follower, in the leader's frame) makes the edge
    undirected: the K terms then weigh the leader's bearing to the
    follower against it (see the module docstring).
    """


    def __init__(self, desired_bearing=(0.6, 0.6, 0.52), horizon=80,
                 period=0.001, weights=None, solver="auto", params=None,
                 reverse_desired_bearing=None, stage_scale=1.0,
                 jacobian_interval=1, bearing_velocity_gain=0.5,
                 leader_velocity_filter=0.2, leader_velocity_noise=None,
                 leader_position_sigma=1e-3):
        self.weights = diagonal_weights(TUNED_WEIGHTS, weights,
                                        "unicycle follower")
        w = self.weights
        model = UnicycleFollowerModel(
            params, 1.0 if reverse_desired_bearing is None else -1.0)
        super().__init__(model, horizon, period,
                         np.concatenate([w["L"], w["M"], w["K"],
                                         w["heading"]]),
                         np.concatenate([w["N"], w["KN"]]), solver,
                         stage_scale, jacobian_interval)
        self.desired_bearing = normalized_desired_bearing(desired_bearing)
        self.leader_frame_bearing = self.desired_bearing \
            if reverse_desired_bearing is None else \
            normalized_desired_bearing(reverse_desired_bearing,
                                       "reverse desired bearing")
        self.set_bearing_velocity_gain(bearing_velocity_gain)
        self.leader_velocity_filter = float(require_positive(
            "leader_velocity_filter", leader_velocity_filter))
        self.fusion = None if leader_velocity_noise is None else \
            LeaderVelocityFusion(period, leader_velocity_noise,
                                 leader_position_sigma)
        # [initialised, v (3), course, course rate, p (3)] of the leader.
        self._leader_index = self.DeclareDiscreteState(9)
        self.DeclareVectorInputPort("follower_pose", 4)
        self.DeclareVectorInputPort("bearing", 3)
        self.DeclareVectorInputPort("leader_message", MESSAGE_SIZE)
        self.DeclareVectorInputPort("distance", 1)
        self.declare_command_output()

    def problem(self, pose, bearing, message, distance, course_rate=0.0):
        """(x0, params, reference); `course_rate` is the estimated rate of
        the leader's course (see `update_extra_state`)."""
        self.check_distance(distance)
        N, h = self.qp.N, self.qp.h
        x0 = np.append(bearing, pose[3])
        params = {"leader_velocity": message[None, 0:3],
                  "distance": np.array([[distance]])}
        # The leader's frame: its course when it moves, else its heading,
        # held over the (short) horizon.
        speed = np.hypot(message[0], message[1])
        course = np.arctan2(message[1], message[0]) if speed > 1e-3 \
            else message[4]
        headings = course + course_rate * h * np.arange(N + 1)
        # The velocity to match: the leader's plus k times the planar offset
        # to the formation point, from bearings and d only: the follower
        # belongs where the leader is seen along g* placed in the leader's
        # frame, at the ground distance the leader's height allows,
        # d g_z / g*_z (a unicycle cannot change its height). Saturated at
        # the unicycle's top speed; zero at g = g*.
        g_w = rotation_z(pose[3]) @ bearing
        g_star_w = rotation_z(course) @ self.desired_bearing
        if abs(g_star_w[2]) > 1e-6 and abs(g_w[2]) > 1e-6:
            scale = g_w[2] / g_star_w[2]
        else:
            scale = 1.0
        offset = distance * (g_w - scale * g_star_w)
        offset[2] = 0.0
        # Feed-forward: the formation point turns with the leader's course,
        # at d* (-g*_w) from the leader.
        arm = -distance * scale * g_star_w
        feedforward = course_rate * np.array([-arm[1], arm[0], 0.0])
        correction = self.bearing_velocity_gain * offset
        top = self.model.params.max_speed
        size = np.linalg.norm(correction)
        if size > top:
            correction *= top / size
        velocity = message[0:3] + feedforward + correction
        # Drive along the velocity to match.
        heading = np.arctan2(velocity[1], velocity[0]) \
            if np.hypot(velocity[0], velocity[1]) > 1e-3 else course
        reference = {"heading_reference": np.array([[heading]]),
                     "bearing": self.desired_bearing[None],
                     "velocity_reference": velocity[None],
                     "leader_rate": np.array([[course_rate]]),
                     "leader_heading": headings[:N, None],
                     "leader_heading_terminal": headings[N:],
                     "reverse_bearing": self.leader_frame_bearing[None]}
        return x0, params, reference

    def read_problem(self, context):
        _, vx, vy, vz, _, course_rate = context.get_discrete_state(
            self._leader_index).get_value()[:6]
        message = self.get_input_port(2).Eval(context).copy()
        message[0:3] = [vx, vy, vz]  # the filtered leader velocity
        return self.problem(self.get_input_port(0).Eval(context),
                            self.get_input_port(1).Eval(context), message,
                            float(self.get_input_port(3).Eval(context)[0]),
                            course_rate)

    def update_extra_state(self, context, discrete_state):
        """Estimates the leader's velocity and the rate of its course (a
        quadrotor leader reports no turn rate: its yaw stays put while its
        path curves).

        Without ``leader_velocity_noise`` the communicated velocity is low-
        pass filtered (time constant ``leader_velocity_filter``). With it,
        the velocity comes from `LeaderVelocityFusion`: the leader's
        position the follower sees, p_f + d Rz(theta) g, fused with the
        communicated velocity of that noise. The course rate is the
        filtered rate of change of the estimated course either way.
        """
        message = self.get_input_port(2).Eval(context)
        state = context.get_discrete_state(self._leader_index).get_value()
        initialised, velocity, course, rate, position = \
            state[0], state[1:4], state[4], state[5], state[6:9]
        tau, h = self.leader_velocity_filter, self.period
        seen = None
        if self.fusion is not None:
            pose = self.get_input_port(0).Eval(context)
            distance = float(self.get_input_port(3).Eval(context)[0])
            self.check_distance(distance)
            seen = pose[0:3] + distance * (
                rotation_z(pose[3]) @ self.get_input_port(1).Eval(context))
        if not initialised:
            if seen is None:
                velocity = message[0:3].copy()
            else:  # a noisy first message can be off by metres per second
                position, velocity = seen, np.zeros(3)
        elif seen is not None:
            position, velocity = self.fusion.update(position, velocity, seen,
                                                    message[0:3])
        else:
            velocity = velocity + h / (tau + h) * (message[0:3] - velocity)
        if np.hypot(velocity[0], velocity[1]) > 1e-3:
            new_course = np.arctan2(velocity[1], velocity[0])
            if initialised:
                raw = wrap_angle(new_course - course) / h
                rate = rate + h / (tau + h) * (raw - rate)
            course = new_course
        else:
            rate = 0.0
        discrete_state.set_value(self._leader_index,
                                 np.concatenate([[1.0], velocity,
                                                 [course, rate], position]))

    def initial_input(self, reference):
        return np.zeros(2)
