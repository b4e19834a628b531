"""The follower MPCs' compiled inputs (`follower_inputs.py`) against the
Python they replaced, on inputs recorded from closed-loop runs."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.library import get_scenario, load_scenario
from bearing_formation.systems.mpc import follower_inputs
from bearing_formation.systems.mpc.quadrotor_follower import (
    QuadrotorFollowerMpc,
)
from bearing_formation.systems.mpc.unicycle_follower import (
    APPROACH_RADII,
    approach_offset,
    bearing_inversion,
)
from bearing_formation.systems.bearing import rotation_z
from bearing_formation.systems.tracking import wrap_angle

SCENARIOS = Path(__file__).parents[1] / "examples" / "scenarios"


# ---- the Python the kernels replaced (session 5's code) ---------------
def python_quadrotor_problem(mpc, state, bearing, message, distance,
                             neighbour_states=None):
    x0 = np.concatenate((bearing, state[6:12], state[3:6]))
    params = {"leader_velocity": message[None, 0:3],
              "distance": np.array([[distance]])}
    c, s = math.cos(state[5]), math.sin(state[5])
    ex, ey, ez = (bearing - mpc.desired_bearing).tolist()
    k = mpc.bearing_velocity_gain * distance
    cx, cy, cz = k * (c * ex - s * ey), k * (s * ex + c * ey), k * ez
    speed = math.sqrt(cx * cx + cy * cy + cz * cz)
    if speed > mpc.GUIDANCE_SPEED:
        scale = mpc.GUIDANCE_SPEED / speed
        cx, cy, cz = cx * scale, cy * scale, cz * scale
    velocity_reference = message[0:3] + (cx, cy, cz)
    reference = {"bearing": mpc.desired_bearing[None],
                 "velocity_reference": velocity_reference[None],
                 "leader_rates": message[None, 3:6],
                 "leader_rpy": message[None, 6:9],
                 "leader_actuation": message[None, 9:13]}
    rows = mpc.clearance
    if rows is not None:
        position, velocity = state[0:3], state[6:9]
        gx, gy, gz = bearing.tolist()
        leader = position + (distance * (c * gx - s * gy),
                             distance * (s * gx + c * gy), distance * gz)
        vx, vy, vz = velocity.tolist()
        limit = rows.SPEED_MARGIN * (math.sqrt(vx * vx + vy * vy + vz * vz)
                                     + mpc._speed_gain)
        entries = rows.reference(
            mpc.qp.N, mpc.qp.h, position, velocity, speed_limit=limit,
            leader_position=leader, leader_velocity=message[0:3],
            neighbour_states=neighbour_states)
        reference.update(entries)
        reference["velocity_reference"] = rows.project(
            entries["clearance_normals"][0], entries["clearance_bounds"][-1],
            velocity_reference, np.eye(3), mpc.weights["D"][0:3])[None]
    return x0, params, reference


def python_disturbance(mpc, plan, state, estimate):
    predicted = plan[13:25]
    dw = state[9:12] - predicted[6:9]
    dv = state[6:9] - predicted[3:6]
    roll, pitch, yaw = state[3:6].tolist()
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    mass = mpc.model.params.mass
    dvx, dvy, dvz = dv.tolist()
    vertical = mass * (cr * sp * cy + sr * sy) * dvx + \
        mass * (cr * sp * sy - sr * cy) * dvy + mass * (cr * cp) * dvz
    deficit = np.empty(4)
    deficit[0:3] = mpc._inertia * dw
    deficit[3] = vertical
    deficit = -deficit / mpc.period
    return np.minimum(np.maximum(
        estimate + mpc.DISTURBANCE_GAIN * deficit, -mpc._disturbance_limit),
        mpc._disturbance_limit)


def python_unicycle_problem(mpc, pose, bearing, message, distance,
                            course_rate, holding, neighbour_states=None):
    N, h = mpc.qp.N, mpc.qp.h
    x0 = np.concatenate((bearing, pose[3:4]))
    velocity = np.ascontiguousarray(message[0:3], dtype=float)
    params = {"leader_velocity": velocity[None],
              "distance": np.array([[distance]])}
    course = math.atan2(message[1], message[0]) if math.hypot(
        message[0], message[1]) > 1e-3 else float(message[4])
    theta = float(pose[3])
    v, w, g_ref, _, blend = bearing_inversion(
        bearing, distance, theta, velocity, mpc.desired_bearing,
        mpc.bearing_velocity_gain, N, h, mpc._max_speed, mpc._half_track,
        course, holding)
    headings = course + course_rate * h * np.arange(N + 1)
    reference = {"bearing": g_ref[:N], "bearing_terminal": g_ref[N],
                 "input_reference": np.array([[v, w]]),
                 "bearing_scale": np.array([[1.0 - 0.9 * blend]]),
                 "leader_heading": headings[:N, None],
                 "leader_heading_terminal": headings[N:],
                 "reverse_bearing": mpc.leader_frame_bearing[None]}
    rows = mpc.clearance
    if rows is not None:
        c, s = math.cos(theta), math.sin(theta)
        look = rows.look_ahead
        px, py, pz = pose[0:3].tolist()
        gx, gy, gz = bearing.tolist()
        point = np.array([px + look * c, py + look * s, pz + look * 0.0])
        leader = np.array([px + distance * (c * gx - s * gy),
                           py + distance * (s * gx + c * gy),
                           pz + distance * gz])
        entries = rows.reference(
            N, h, point, speed_limit=mpc._point_speed_limit,
            leader_position=leader, leader_velocity=velocity,
            neighbour_states=neighbour_states)
        reference.update(entries)
        jacobian = np.array([[c, -look * s], [s, look * c], [0.0, 0.0]])
        reference["input_reference"] = rows.project(
            entries["clearance_normals"][0], entries["clearance_bounds"][-1],
            reference["input_reference"][0], jacobian,
            mpc.weights["M"])[None]
    return x0, params, reference


def python_leader_update(mpc, leader, message, holding, bearing, distance,
                         pose):
    """`update_extra_state` (both branches: the low-pass filter and the
    noisy link's fusion)."""
    initialised, velocity, course, rate, position = leader[0], \
        leader[1:4], float(leader[4]), float(leader[5]), leader[6:9]
    tau, h = mpc.leader_velocity_filter, mpc.period
    seen = None
    if mpc.fusion is not None:
        seen = pose[0:3] + distance * (rotation_z(pose[3]) @ bearing)
    if not initialised:
        if seen is None:
            velocity = message[0:3].copy()
        else:
            position, velocity = seen, np.zeros(3)
    elif seen is not None:
        position, velocity = mpc.fusion.update(position, velocity, seen,
                                               message[0:3])
    else:
        velocity = velocity + h / (tau + h) * (message[0:3] - velocity)
    vx, vy, _ = velocity.tolist()
    if math.hypot(vx, vy) > 1e-3:
        new_course = math.atan2(vy, vx)
        if initialised:
            raw = wrap_angle(new_course - course) / h
            rate = rate + h / (tau + h) * (raw - rate)
        course = new_course
    else:
        rate = 0.0
    out = np.empty(9)
    out[0], out[1:4], out[4], out[5] = 1.0, velocity, course, rate
    out[6:9] = position
    holds = not holding and approach_offset(
        bearing, distance, float(pose[3]), mpc.desired_bearing,
        course) < APPROACH_RADII[0]
    return out, holds


# ---- recorded inputs -----------------------------------------------------
def _record(name, duration):
    """Every MPC's inputs at each step of `duration` s of `name`."""
    with warnings.catch_warnings():
        # six-agents.yaml's bearings are written to 2 digits (normalised,
        # with a warning that tests/test_scenario_files.py checks).
        warnings.filterwarnings("ignore", ".*desired bearing .* normalised",
                                UserWarning)
        built = build(load_scenario(name))
    records = {key: [] for key in built.mpcs}
    for key, mpc in built.mpcs.items():
        def read_inputs(context, discrete, mpc=mpc, log=records[key],
                        original=mpc.read_inputs):
            ports = mpc._problem_ports
            values = context.get_discrete_state()
            neighbours = None if mpc._neighbour_port is None else \
                mpc._neighbour_port.Eval(context).copy()
            entry = dict(
                own=ports[0].Eval(context).copy(),
                bearing=np.array(mpc.bearing_input(context), dtype=float),
                message=ports[2].Eval(context).copy(),
                distance=float(ports[3].Eval(context)[0]),
                neighbours=neighbours,
                plan=values.get_value(mpc._plan_index).copy())
            if isinstance(mpc, QuadrotorFollowerMpc):
                entry["estimate"] = values.get_value(
                    mpc._disturbance_index).copy()
            else:
                entry["leader"] = values.get_value(mpc._leader_index).copy()
                entry["holding"] = bool(values.get_value(
                    mpc._holding_index)[0])
            log.append(entry)
            return original(context, discrete)
        mpc.read_inputs = read_inputs
    built.simulate(duration)
    return built, records


# team-noise: the unicycles' fusion of the noisy link; six-agents: the
# neighbours' states in the clearance rows.
@pytest.fixture(scope="module", params=[
    ("team", 0.25), ("team-obstacles", 0.15), ("team-noise", 0.12),
    (str(SCENARIOS / "six-agents.yaml"), 0.07)])
def recorded(request):
    return _record(*request.param)


def _same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray) or isinstance(b[key], np.ndarray):
            assert np.shape(a[key]) == np.shape(b[key]), key
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-12,
                                       err_msg=key)
        else:
            assert a[key] == b[key], key


def _problems(mpc, r):
    """(compiled, Python) problems of the record `r`."""
    if isinstance(mpc, QuadrotorFollowerMpc):
        args = (r["own"], r["bearing"], r["message"], r["distance"],
                r["neighbours"])
        return mpc.problem(*args), python_quadrotor_problem(mpc, *args)
    message = r["message"].copy()
    message[0:3] = r["leader"][1:4]
    args = (r["own"], r["bearing"], message, r["distance"], r["leader"][5],
            r["holding"], r["neighbours"])
    return mpc.problem(*args), python_unicycle_problem(mpc, *args)


def test_the_recordings_cover_the_branches(recorded):
    built, records = recorded
    name = built.scenario.name
    fusion = [key for key, mpc in built.mpcs.items()
              if getattr(mpc, "fusion", None) is not None]
    neighbours = [key for key in records
                  if records[key][0]["neighbours"] is not None]
    assert bool(fusion) == (name == "team-noise")
    assert bool(neighbours) == (name == "six-agents")


def test_problems_equal_the_python_they_replaced(recorded):
    built, records = recorded
    checked = 0
    for key, mpc in built.mpcs.items():
        for r in records[key]:
            new, old = _problems(mpc, r)
            np.testing.assert_allclose(new[0], old[0], rtol=0, atol=1e-12)
            _same(new[1], old[1])
            _same(new[2], old[2])
            checked += 1
    assert checked > 300


def test_estimators_equal_the_python_they_replaced(recorded):
    built, records = recorded
    for key, mpc in built.mpcs.items():
        for r in records[key]:
            if isinstance(mpc, QuadrotorFollowerMpc):
                if r["plan"][0] == 0.0:
                    continue
                new = follower_inputs.disturbance_update(
                    r["plan"], r["own"], r["estimate"], mpc._inertia,
                    mpc.model.params.mass, mpc.period, mpc.DISTURBANCE_GAIN,
                    mpc._disturbance_limit)
                np.testing.assert_allclose(
                    new, python_disturbance(mpc, r["plan"], r["own"],
                                            r["estimate"]),
                    rtol=0, atol=1e-12)
            else:
                new, holds = mpc.leader_update(
                    r["leader"], r["holding"], r["own"], r["message"],
                    r["distance"], r["bearing"])
                old, old_holds = python_leader_update(
                    mpc, r["leader"], r["message"], r["holding"],
                    r["bearing"], r["distance"], r["own"])
                np.testing.assert_allclose(new, old, rtol=0, atol=1e-12)
                assert holds == old_holds


def test_a_non_finite_deficit_leaves_the_estimate():
    mpc = QuadrotorFollowerMpc()
    plan = np.zeros(mpc.qp.n + 1)
    state = np.zeros(12)
    state[9] = np.nan
    assert follower_inputs.disturbance_update(
        plan, state, np.zeros(4), mpc._inertia, mpc.model.params.mass,
        mpc.period, mpc.DISTURBANCE_GAIN, mpc._disturbance_limit).size == 0


def test_a_fused_step_reads_what_the_two_calls_read():
    """`read_inputs` against `update_extra_state` then `read_problem` on
    the same context: the plumbing only (both run the same kernels; the
    tests above compare those with the Python they replaced)."""
    built = build(get_scenario("team"))
    simulator = Simulator(built.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(0.05)
    root = simulator.get_context()
    for mpc in built.mpcs.values():
        context = mpc.GetMyContextFromRoot(root)
        fused = context.get_discrete_state().Clone()
        split = context.get_discrete_state().Clone()
        a = mpc.read_inputs(context, fused)
        mpc.update_extra_state(context, split)
        b = mpc.read_problem(context)
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)
        _same(a[1], b[1])
        _same(a[2], b[2])
        for i in range(fused.num_groups()):
            np.testing.assert_allclose(fused.get_value(i), split.get_value(i),
                                       rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", ["state", "bearing", "message",
                                 "neighbour_states"])
def test_problem_checks_its_arrays_for_the_kernels(bad):
    """The kernels index without bounds checks: `problem` checks the
    shapes first (quadrotor 12/3/13, unicycle 4/3/5, 6 per neighbour)."""
    from bearing_formation.systems.mpc.clearance import (
        ClearanceRows,
        KnownBody,
    )
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerMpc,
    )
    rows = ClearanceRows(neighbours=(KnownBody("other", 0.2),))
    for mpc, sizes in ((QuadrotorFollowerMpc(clearance=rows), (12, 3, 13)),
                       (UnicycleFollowerMpc(clearance=rows), (4, 3, 5))):
        good = dict(state=np.zeros(sizes[0]),
                    bearing=np.array([1.0, 0.0, 0.0]),
                    message=np.zeros(sizes[2]), neighbour_states=np.ones(6))
        good["state"][2] = 1.0
        mpc.problem(good["state"], good["bearing"], good["message"], 1.0,
                    neighbour_states=good["neighbour_states"])
        args = dict(good, **{bad: np.zeros(good[bad].size + 1)})
        name = "pose" if bad == "state" and sizes[0] == 4 else bad
        with pytest.raises(ValueError, match=name):
            mpc.problem(args["state"], args["bearing"], args["message"], 1.0,
                        neighbour_states=args["neighbour_states"])
