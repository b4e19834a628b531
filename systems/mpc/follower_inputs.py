"""The follower MPCs' inputs to their problems, compiled: one call per
follower and step turns the input vectors into the problem's arrays (the
reference, the bearing inversion, the clearance rows and the estimators
updated before a step), instead of 25-40 us of interpreted glue.

Each kernel is the arithmetic of the Python it replaced, in the same
order (tests/test_follower_inputs.py compares them with that Python on
recorded inputs)."""

import math

import numpy as np
from numba import njit

from bearing_formation.systems.mpc.clearance import _project, _reference
# A module, not its names: it imports this one (through follower.py);
# the kernels look its functions up when they compile.
from bearing_formation.systems.mpc import unicycle_follower as _unicycle


@njit(cache=True, inline="always")
def _rows(point, velocity, ramp, speed_limit, leader, leader_velocity,
          clearance, horizon, step):
    """`ClearanceRows.reference` from the rows' packed arguments
    `clearance` = (has rows, has a leader, fixed normals, fixed gaps,
    neighbour states, radius, radii, clearance, rate) (see
    `clearance_arguments`)."""
    _, has_leader, fixed_normals, fixed_gaps, neighbours, radius, radii, \
        gap, rate = clearance
    if not has_leader:
        leader = leader_velocity = np.empty(0)
    return _reference(point, fixed_normals, fixed_gaps, leader,
                      leader_velocity, neighbours, radius, radii, gap, rate,
                      velocity, ramp, step, horizon, speed_limit)


_NO_ROWS = (False, False, np.zeros((0, 3)), np.zeros(0), np.zeros(0), 0.0,
            np.zeros(0), 0.0, 0.0)


def clearance_arguments(rows, fixed=None, neighbour_states=None):
    """The packed `clearance` argument of the kernels for the
    `ClearanceRows` `rows` (None: no rows): `fixed`, the obstacles'
    (normals (F, 3), gaps (F,)) at this step's point
    (`ClearanceRows.obstacle_rows`; None: no obstacles), and the
    neighbours' states."""
    if rows is None:
        return _NO_ROWS
    if rows.obstacles:
        normals, gaps = fixed
    else:
        normals, gaps = _NO_ROWS[2], _NO_ROWS[3]
    neighbours = _NO_ROWS[4] if not rows.neighbours or \
        neighbour_states is None else \
        np.asarray(neighbour_states, dtype=float).ravel()
    return (True, rows.leader is not None, normals, gaps, neighbours,
            rows.radius, rows.body_radii, rows.clearance, rows.rate)


def fixed_clearance_arguments(rows):
    """`clearance_arguments` of `rows` when they are the same every step
    (no rows, or neither obstacles nor neighbours: kept, 1.5 us a step),
    else None."""
    if rows is not None and (rows.obstacles or rows.neighbours):
        return None
    return clearance_arguments(rows)


@njit(cache=True)
def quadrotor_problem(state, bearing, message, distance, desired, gain,
                      guidance_speed, horizon, step, clearance, ramp,
                      speed_margin, speed_gain, velocity_weights):
    """`QuadrotorFollowerMpc.problem`'s arrays: (x0 (12), the velocity
    to match (1, 3), clearance normals (1, K, 3), bounds (N, K), far);
    `clearance` empty (no rows) or the packed rows' arguments."""
    x0 = np.empty(12)
    x0[0:3] = bearing
    x0[3:9] = state[6:12]
    x0[9:12] = state[3:6]
    c, s = math.cos(state[5]), math.sin(state[5])
    ex = bearing[0] - desired[0]
    ey = bearing[1] - desired[1]
    ez = bearing[2] - desired[2]
    k = gain * distance
    cx, cy, cz = k * (c * ex - s * ey), k * (s * ex + c * ey), k * ez
    speed = math.sqrt(cx * cx + cy * cy + cz * cz)
    if speed > guidance_speed:
        scale = guidance_speed / speed
        cx, cy, cz = cx * scale, cy * scale, cz * scale
    velocity_reference = np.empty((1, 3))
    velocity_reference[0, 0] = message[0] + cx
    velocity_reference[0, 1] = message[1] + cy
    velocity_reference[0, 2] = message[2] + cz
    if not clearance[0]:
        return x0, velocity_reference, np.empty((1, 0, 3)), \
            np.empty((horizon, 0)), False
    position, velocity = state[0:3], state[6:9]
    gx, gy, gz = bearing[0], bearing[1], bearing[2]
    leader = np.empty(3)
    leader[0] = position[0] + distance * (c * gx - s * gy)
    leader[1] = position[1] + distance * (s * gx + c * gy)
    leader[2] = position[2] + distance * gz
    vx, vy, vz = velocity[0], velocity[1], velocity[2]
    limit = speed_margin * (math.sqrt(vx * vx + vy * vy + vz * vz)
                            + speed_gain)
    normals, bounds, far = _rows(
        np.ascontiguousarray(position), np.ascontiguousarray(velocity), ramp,
        limit, leader, np.ascontiguousarray(message[0:3]), clearance,
        horizon, step)
    _project(normals, bounds[-1], velocity_reference[0], np.eye(3),
             velocity_weights)
    return x0, velocity_reference, normals.reshape((1,) + normals.shape), \
        bounds, far


@njit(cache=True)
def disturbance_update(plan, state, estimate, inertia, mass, period, gain,
                       limit):
    """`QuadrotorFollowerMpc.update_extra_state`'s new estimate (4), or an
    empty array when the deficit is not finite (no update)."""
    predicted = plan[13:25]  # X[1]
    roll, pitch, yaw = state[3], state[4], state[5]
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    dvx = state[6] - predicted[3]
    dvy = state[7] - predicted[4]
    dvz = state[8] - predicted[5]
    vertical = mass * (cr * sp * cy + sr * sy) * dvx + \
        mass * (cr * sp * sy - sr * cy) * dvy + mass * (cr * cp) * dvz
    deficit = np.empty(4)
    for i in range(3):
        deficit[i] = -(inertia[i] * (state[9 + i] - predicted[6 + i])) \
            / period
    deficit[3] = -vertical / period
    for i in range(4):
        if not np.isfinite(deficit[i]):
            return np.empty(0)
    out = np.empty(4)
    for i in range(4):
        out[i] = min(max(estimate[i] + gain * deficit[i], -limit[i]),
                     limit[i])
    return out


@njit(cache=True, inline="always")
def _wrap(angle):
    """`tracking.wrap_angle` of a float."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


@njit(cache=True)
def unicycle_leader_update(leader, message, fused, h, weight, holding,
                           bearing, distance, heading, desired):
    """`UnicycleFollowerMpc.update_extra_state`: the new leader estimate
    [initialised, v (3), course, course rate, p (3)] from the last
    (`leader`) and the `message`: `fused` [p, v] when the fusion gave them,
    else (empty) the message low-pass filtered (`weight` = h / (tau + h),
    h the period), the course's rate filtered the same way; and whether
    the approach hands over now (not `holding` yet and within
    APPROACH_RADII[0] of the formation point)."""
    out = leader.copy()
    initialised = leader[0] != 0.0
    for i in range(3):
        if fused.size:
            out[6 + i], out[1 + i] = fused[i], fused[3 + i]
        elif initialised:
            out[1 + i] = leader[1 + i] + weight * (message[i] - leader[1 + i])
        else:
            out[1 + i] = message[i]
    vx, vy = out[1], out[2]
    course, rate = leader[4], leader[5]
    if math.hypot(vx, vy) > 1e-3:
        new_course = math.atan2(vy, vx)
        if initialised:
            raw = _wrap(new_course - course) / h
            rate = rate + weight * (raw - rate)
        course = new_course
    else:
        rate = 0.0
    out[0] = 1.0
    out[4], out[5] = course, rate
    holds = not holding and _unicycle.approach_offset(
        bearing, distance, heading, desired, course) < \
        _unicycle.APPROACH_RADII[0]
    return out, holds


@njit(cache=True)
def unicycle_problem(pose, bearing, message, distance, leader, holding,
                     desired, gain, horizon, step, max_speed, half_track,
                     clearance, look_ahead, speed_limit, metric):
    """`UnicycleFollowerMpc.problem`'s arrays from the last leader
    estimate `leader` (its velocity and course rate replace the message's
    velocity): (x0 (4), leader velocity (1, 3), g_ref (N + 1, 3), input
    reference (1, 2), bearing scale (1, 1), headings (N + 1), clearance
    normals (1, K, 3), bounds (N, K), far)."""
    x0 = np.empty(4)
    x0[0:3] = bearing
    x0[3] = pose[3]
    velocity = np.empty((1, 3))
    velocity[0] = leader[1:4]
    vx, vy = leader[1], leader[2]
    course = math.atan2(vy, vx) if math.hypot(vx, vy) > 1e-3 else message[4]
    theta = pose[3]
    v, w, g_ref, _, blend = _unicycle.bearing_inversion(
        bearing, distance, theta, velocity[0], desired, gain, horizon, step,
        max_speed, half_track, course, holding)
    headings = np.empty(horizon + 1)
    rate = leader[5] * step
    for k in range(horizon + 1):
        headings[k] = course + rate * k
    command = np.empty((1, 2))
    command[0, 0], command[0, 1] = v, w
    scale = np.empty((1, 1))
    scale[0, 0] = 1.0 - 0.9 * blend
    if not clearance[0]:
        return x0, velocity, g_ref, command, scale, headings, \
            np.empty((1, 0, 3)), np.empty((horizon, 0)), False
    c, s = math.cos(theta), math.sin(theta)
    px, py, pz = pose[0], pose[1], pose[2]
    gx, gy, gz = bearing[0], bearing[1], bearing[2]
    point = np.empty(3)
    point[0] = px + look_ahead * c
    point[1] = py + look_ahead * s
    point[2] = pz + look_ahead * 0.0
    position = np.empty(3)
    position[0] = px + distance * (c * gx - s * gy)
    position[1] = py + distance * (s * gx + c * gy)
    position[2] = pz + distance * gz
    normals, bounds, far = _rows(point, np.zeros(3), -1.0, speed_limit,
                                 position, velocity[0], clearance,
                                 horizon, step)
    jacobian = np.zeros((3, 2))
    jacobian[0, 0], jacobian[0, 1] = c, -look_ahead * s
    jacobian[1, 0], jacobian[1, 1] = s, look_ahead * c
    _project(normals, bounds[-1], command[0], jacobian, metric)
    return x0, velocity, g_ref, command, scale, headings, \
        normals.reshape((1,) + normals.shape), bounds, far
