"""Bodies with a size and obstacles: radii, obstacle shapes and their
checks, clearances, collisions and their plot (fast: no simulation)."""

import math
import types

import numpy as np
import pytest
import yaml

from bearing_formation.diagrams.clearance import (
    clearance_summary, collision_intervals, collisions_after)
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.plots import draw_obstacles, plot_clearance
from bearing_formation.diagrams.report import write_report
from bearing_formation.diagrams.scenario import (
    AgentSpec, ObstacleSpec, default_radius)
from bearing_formation.diagrams.scenario_io import (
    ScenarioFileError, dump_scenario, equal_scenarios, scenario_from_dict,
    scenario_to_dict)

PILLAR = {"name": "pillar", "shape": "cylinder", "center": [2.0, 0.0, 1.5],
          "radius": 0.1, "height": 3.0}


def test_default_radii_come_from_the_geometry():
    # Farthest rotor centre (0.13, 0.22) plus the 0.07-m rotor disc.
    np.testing.assert_allclose(default_radius("quadrotor"),
                               math.hypot(0.13, 0.22) + 0.07, atol=1e-12)
    # Half diagonal of 0.18 m x 0.215 m (body length, wheels' outer faces).
    np.testing.assert_allclose(default_radius("unicycle"),
                               math.hypot(0.09, 0.1075), atol=1e-12)
    agent = AgentSpec(name="a", kind="unicycle", role="tracker",
                      position=(0, 0, 0), radius=0.5)
    assert agent.body_radius == 0.5


@pytest.mark.parametrize("point, expected", [
    ((2.0, 0.5, 1.0), 0.4),        # beside the pillar
    ((2.0, 0.0, 4.0), 1.0),        # above its top
    ((2.0, 0.05, 1.5), -0.05),     # inside, nearer the side than the caps
    ((2.4, 0.0, 3.3), math.hypot(0.3, 0.3)),  # off the rim
])
def test_pillar_signed_distance_is_exact(point, expected):
    pillar = ObstacleSpec(**PILLAR)
    np.testing.assert_allclose(pillar.signed_distance(np.array(point)),
                               expected, atol=1e-12)


def test_sphere_and_box_signed_distances_are_exact():
    sphere = ObstacleSpec("ball", "sphere", (1, 1, 1), radius=0.5)
    box = ObstacleSpec("crate", "box", (0, 0, 0), size=(2, 1, 4))
    points = np.array([[1, 1, 3], [0.5, 0.2, 0], [2, 1.5, 0], [3, 0, 0]]).T
    np.testing.assert_allclose(sphere.signed_distance(points),
                               [1.5, np.sqrt(0.25 + 0.64 + 1) - 0.5,
                                np.sqrt(1 + 0.25 + 1) - 0.5,
                                np.sqrt(4 + 1 + 1) - 0.5], atol=1e-12)
    np.testing.assert_allclose(box.signed_distance(points),
                               [np.hypot(0.5, 1.0), -0.3, np.hypot(1, 1), 2],
                               atol=1e-12)
    distance, gradient = box.signed_distance_gradient([3.0, 0.1, 0.2])
    np.testing.assert_allclose(distance, 2.0, atol=1e-9)
    np.testing.assert_allclose(gradient, [1, 0, 0], atol=1e-6)


def _team_with(obstacles=None, **agent0):
    data = scenario_to_dict(get_scenario("team"))
    if obstacles is not None:
        data["obstacles"] = obstacles
    data["agents"][0].update(agent0)
    return data


def test_an_obstacle_over_an_agents_start_is_rejected_by_name():
    # ugv_1 starts at (-0.3, 0, 0) with radius 0.14: a ball 0.1 m from its
    # centre overlaps it.
    ball = {"name": "ball", "shape": "sphere", "center": [-0.3, 0.1, 0.0],
            "radius": 0.05}
    with pytest.raises(ScenarioFileError, match=r"^obstacles\[0\]: sphere "
                       r"'ball' overlaps the start of agent 'ugv_1' at "
                       r"\[-0.3, 0.0, 0.0\] \(clearance -0.090 m"):
        scenario_from_dict(_team_with([ball]))


def test_an_overlapping_start_from_a_file_exits_2(tmp_path, capsys):
    data = _team_with([dict(PILLAR, center=[0.0, 0.0, 1.5])])
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["run", str(path), "--duration", "0.01", "--no-plots",
                 "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert "obstacles[0]: cylinder 'pillar' overlaps the start of agent " \
        "'uav_leader'" in error


@pytest.mark.parametrize("change, message", [
    ({"radius": None}, r"obstacles\[0\]\.radius: missing: a cylinder"),
    ({"height": -1}, r"obstacles\[0\]\.height: must be positive, got -1"),
    ({"size": [1, 1, 1]}, r"obstacles\[0\]\.size: a cylinder has no size"),
    ({"shape": "cone"}, r"obstacles\[0\]\.shape: must be one of sphere, "
                        r"cylinder, box; got 'cone'"),
    ({"center": [1, 2]}, r"obstacles\[0\]\.center: must be a list of 3"),
    ({"name": "ugv_2"}, r"obstacles\[0\]\.name: duplicate name 'ugv_2'"),
    ({"colour": "red"}, r"obstacles\[0\]\.colour: unknown key"),
])
def test_bad_obstacles_name_their_key_path(change, message):
    obstacle = {k: v for k, v in dict(PILLAR, **change).items()
                if v is not None}
    with pytest.raises(ScenarioFileError, match=f"^{message}"):
        scenario_from_dict(_team_with([obstacle]))


def test_a_bad_radius_names_its_agent():
    with pytest.raises(ScenarioFileError,
                       match=r"^agents\[0\]\.radius: must be positive"):
        scenario_from_dict(_team_with(radius=0.0))


def test_obstacles_and_radii_survive_an_export():
    scenario = scenario_from_dict(_team_with(
        [PILLAR, {"name": "crate", "shape": "box", "center": [3, 1, 0.2],
                  "size": [0.4, 0.4, 0.4]}], radius=0.4))
    again = scenario_from_dict(yaml.safe_load(dump_scenario(scenario)))
    assert equal_scenarios(scenario, again)
    assert again.obstacles[1].size == (0.4, 0.4, 0.4)
    assert again.agents[0].body_radius == 0.4
    # Without obstacles or radii the export has no such keys.
    text = dump_scenario(get_scenario("team"))
    assert "obstacles" not in text and "radius" not in text


def test_collision_intervals_cover_each_stretch_below_zero():
    times = np.arange(10) * 0.1
    clearance = np.array([-1, -1, 1, 1, -0.1, 1, 1, 1, -1, -1])
    intervals = collision_intervals(times, clearance)
    np.testing.assert_allclose(intervals, [(0.0, 0.2), (0.4, 0.1),
                                           (0.8, 0.1)], atol=1e-12)
    assert collision_intervals(times, np.ones(10)) == []


def _fake_run(tmp_positions):
    """A run of two unicycles and a pillar from given positions."""
    data = scenario_to_dict(get_scenario("ugv-ugv"))
    data["obstacles"] = [dict(PILLAR, center=[1.0, 0.0, 1.5])]
    scenario = scenario_from_dict(data)
    times = np.arange(tmp_positions[0].shape[1]) * 0.5
    agents = {}
    for agent, positions in zip(scenario.agents, tmp_positions):
        pose = np.vstack([positions, np.zeros(positions.shape[1])])
        agents[agent.name] = types.SimpleNamespace(times=times, pose=pose)
    return types.SimpleNamespace(scenario=scenario, agents=agents)


def test_clearances_count_radii_and_obstacles(tmp_path):
    r = default_radius("unicycle")
    leader = np.array([[0.0, 0.0, 0.0, 0.0], [0, 0, 0, 0], [0, 0, 0, 0]])
    # The follower drives through the leader (0.2 m apart), then through
    # the pillar at x = 1 (radius 0.1), then clear.
    follower = np.array([[0.2, 0.7, 1.0, 1.6], [0, 0, 0, 0], [0, 0, 0, 0]])
    run = _fake_run([leader, follower])
    safety = clearance_summary(run)
    assert [c["between"] for c in safety["collisions"]] == [
        ["ugv_leader", "ugv_follower"], ["ugv_follower", "pillar"]]
    np.testing.assert_allclose(
        [(c["first_time_s"], c["duration_s"]) for c in safety["collisions"]],
        [(0.0, 0.5), (1.0, 0.5)], atol=1e-12)
    # At x = 1 the follower's centre (z = 0) lies on the pillar's bottom
    # face (the pillar stands on the ground): distance 0, clearance -r.
    np.testing.assert_allclose(safety["min_clearance_m"], -r, atol=1e-12)
    np.testing.assert_allclose(
        safety["agents"]["ugv_leader"]["min_clearance_m"], 0.2 - 2 * r,
        atol=1e-12)
    assert safety["agents"]["ugv_follower"]["radius_m"] == r
    assert collisions_after(safety["collisions"], 1.2) == \
        safety["collisions"][1:]
    assert plot_clearance(run, str(tmp_path)).endswith("clearance.png")
    assert (tmp_path / "clearance.png").stat().st_size > 0


def test_every_obstacle_shape_is_drawn_in_2d_and_3d():
    from matplotlib.figure import Figure
    obstacles = [ObstacleSpec(**PILLAR),
                 ObstacleSpec("ball", "sphere", (1, 1, 1), radius=0.5),
                 ObstacleSpec("crate", "box", (0, 0, 0), size=(2, 1, 4))]
    fig = Figure()
    flat = fig.add_subplot(1, 2, 1)
    draw_obstacles(flat, obstacles)
    assert len(flat.patches) == 3  # two discs and a rectangle
    solid = fig.add_subplot(1, 2, 2, projection="3d")
    draw_obstacles(solid, obstacles, three_d=True)
    # Pillar: 2 rims + 4 sides; ball: 5 circles; box: 12 edges.
    assert len(solid.lines) == 6 + 5 + 12


def test_report_lists_clearance_and_collisions(tmp_path):
    summary = {"scenario": "s", "duration_s": 1.0, "wall_time_s": 1.0,
               "agents": {"a": {"kind": "unicycle", "role": "leader",
                                "final_position": [0, 0, 0],
                                "min_clearance_m": -0.1, "radius_m": 0.14}},
               "edges": [], "min_clearance_m": -0.1,
               "collisions": [{"between": ["a", "pillar"],
                               "first_time_s": 0.5, "duration_s": 0.25}]}
    text = open(write_report(summary, "d", [], str(tmp_path))).read()
    assert "Minimum clearance: -0.100 m; a -0.1 m (radius 0.140 m)." in text
    assert "| a / pillar | 0.50 | 0.25 |" in text


# ---- the followers' clearance rows ------------------------------------

def _unicycle_rows_problem():
    """A unicycle's model with a pillar's and the leader's rows, a plan of
    3 stages driving at the pillar and its reference."""
    from bearing_formation.systems.mpc.clearance import (
        ClearanceModel, ClearanceRows, KnownBody, unicycle_point_velocity)
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerModel)
    rows = ClearanceRows([ObstacleSpec(**PILLAR)], radius=0.14,
                         leader=KnownBody("leader", 0.3), look_ahead=0.1)
    model = ClearanceModel(UnicycleFollowerModel(), rows,
                           unicycle_point_velocity(0.1), [3], [0, 1])
    ref = rows.reference(3, 0.001, np.array([1.7, 0.05, 0.0]),
                         leader_position=np.array([1.5, 0.3, 2.0]),
                         leader_velocity=np.array([0.1, 0.0, 0.0]))
    X = np.array([[0.6, 0.6, 0.52, 0.05]] * 4)
    U = np.array([[0.3, 0.2], [0.1, -0.5], [0.35, 1.0]])
    ref.update({"bearing": X[:3, :3], "input_reference": np.zeros((1, 2)),
                "leader_heading": np.zeros((1, 1)),
                "reverse_bearing": np.zeros((1, 3)),
                "bearing_scale": np.ones((1, 1))})
    return model, X, U, ref


def test_clearance_rows_jacobians_match_finite_differences():
    model, X, u, ref = _unicycle_rows_problem()
    assert model.nr == 8 + 2
    # Driving at the pillar at 0.3 m/s: its row binds, the leader's not.
    x = X[:3]
    r, Jx, Ju = model.stage_residuals(x, u, ref)
    assert r[0, 8] > 0.0 and r[0, 9] == 0.0
    np.testing.assert_allclose(model.slack(np.vstack([x, x[:1]]), u, ref),
                               r[:, 8:].max(), atol=1e-12)
    step = 1e-7
    for j in range(2):
        du = np.zeros(2)
        du[j] = step
        numeric = (model.stage_residuals(x, u + du, ref)[0][:, 8:]
                   - r[:, 8:]) / step
        np.testing.assert_allclose(Ju[:, 8:, j], numeric, atol=1e-5)
    dx = np.zeros(4)
    dx[3] = step
    numeric = (model.stage_residuals(x + dx, u, ref)[0][:, 8:]
               - r[:, 8:]) / step
    np.testing.assert_allclose(Jx[:, 8:, 3], numeric, atol=1e-5)


def test_rows_far_from_binding_are_skipped_exactly():
    # A unicycle 3.8 m from its leader (the team's): no row can bind within
    # its speed bound, and the skipped rows are what the full ones give.
    from bearing_formation.systems.mpc.clearance import (
        ClearanceModel, ClearanceRows, KnownBody, unicycle_point_velocity)
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerModel)
    rows = ClearanceRows(radius=0.14, leader=KnownBody("leader", 0.33),
                         look_ahead=0.1)
    model = ClearanceModel(UnicycleFollowerModel(), rows,
                           unicycle_point_velocity(0.1), [3], [0, 1])
    leader = dict(leader_position=np.array([2.0, 2.0, 3.0]),
                  leader_velocity=np.array([0.1, 0.0, 0.0]))
    far = rows.reference(4, 0.001, np.zeros(3), speed_limit=1.3, **leader)
    assert far["clearance_far"]
    assert not rows.reference(4, 0.001, np.zeros(3), **leader)[
        "clearance_far"]  # no speed bound given: never skipped
    near = rows.reference(4, 0.001, np.array([1.8, 1.8, 2.4]),
                          speed_limit=1.3, **leader)
    assert not near["clearance_far"]
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=(4, 3)), rng.uniform(-3, 3, 4)])
    u = np.column_stack([rng.uniform(-0.4, 0.4, 4), rng.uniform(-4, 4, 4)])
    base = {"bearing": x[:, :3], "input_reference": np.zeros((1, 2)),
            "leader_heading": np.zeros((1, 1)),
            "reverse_bearing": np.zeros((1, 3)),
            "bearing_scale": np.ones((1, 1))}
    full = dict(far, clearance_far=False, **base)
    skipped = dict(far, **base)
    for a, b in zip(model.stage_residuals(x, u, skipped),
                    model.stage_residuals(x, u, full)):
        np.testing.assert_array_equal(a, b)
    assert model.slack(np.vstack([x, x[:1]]), u, skipped) == 0.0
    assert not model.active_rows(np.vstack([x, x[:1]]), u, skipped).any()


def test_binding_rows_and_offsets_follow_the_residual_formula():
    from bearing_formation.systems.mpc.clearance import unicycle_point_velocity
    model, X, U, ref = _unicycle_rows_problem()
    velocity = unicycle_point_velocity(0.1)(X[:3], U, False)[0]
    normals = ref["clearance_normals"][0]
    for offsets in (None, np.array([[0.0, 0.05]]),
                    np.array([[-1.0, 0.0], [0.0, 0.2], [0.0, -1.0]])):
        held = dict(ref)
        if offsets is not None:
            held["clearance_offsets"] = offsets
        o = np.zeros((1, 2)) if offsets is None else offsets
        # max(0, b + o - n . q') per stage and row, capped.
        residual = np.minimum(np.maximum(
            ref["clearance_bounds"] + o - velocity @ normals.T, 0.0),
            model.rows.max_offset)
        np.testing.assert_allclose(model.offsets(X, U, held), residual,
                                   rtol=0, atol=1e-15)
        np.testing.assert_array_equal(model.active_rows(X, U, held),
                                      (residual > 0).any(axis=0))
    assert model.active_rows(X, U, ref)[0]  # the pillar's row binds


@pytest.mark.parametrize("key, value, message", [
    ("clearance_bounds", np.zeros((2, 2)), r"clearance_bounds .*\(2, 2\)"),
    ("clearance_bounds", np.zeros((3, 1)), r"clearance_bounds .*\(3, 1\)"),
    ("clearance_offsets", np.zeros((1, 3)), r"clearance_offsets .*\(1, 3\)"),
    ("clearance_normals", np.zeros((2, 3)), r"clearance_normals .*\(2, 3\)"),
])
def test_rows_of_the_wrong_shape_raise(key, value, message):
    model, X, U, ref = _unicycle_rows_problem()
    ref[key] = value
    for call in (lambda: model.stage_residuals(X[:3], U, ref),
                 lambda: model.offsets(X, U, ref),
                 lambda: model.active_rows(X, U, ref),
                 lambda: model.slack(X, U, ref)):
        with pytest.raises(ValueError, match=message):
            call()


def test_projected_reference_meets_the_condition():
    from bearing_formation.systems.mpc.clearance import ClearanceRows
    normals = np.array([[1.0, 0.0, 0.0]])
    value = ClearanceRows.project(normals, np.array([0.4]),
                                  np.array([0.1, 0.2, 0.0]), np.eye(3),
                                  np.ones(3))
    np.testing.assert_allclose(value, [0.4, 0.2, 0.0], atol=1e-12)
    # Already safe: unchanged.
    np.testing.assert_allclose(ClearanceRows.project(
        normals, np.array([0.0]), value, np.eye(3), np.ones(3)), value)


def test_compiled_rows_match_their_definition():
    """`ClearanceRows.reference` (compiled) against the docstring's
    formulas: an obstacle, the leader and two neighbours, with the ramp."""
    from bearing_formation.diagrams.scenario import ObstacleSpec
    from bearing_formation.systems.mpc.clearance import (
        ClearanceRows, KnownBody)
    pillar = ObstacleSpec(name="pillar", shape="cylinder",
                          center=(1.0, 0.5, 1.5), radius=0.1, height=3.0)
    rows = ClearanceRows([pillar], radius=0.3, clearance=0.1, rate=2.0,
                         leader=KnownBody("leader", 0.25),
                         neighbours=(KnownBody("a", 0.2), KnownBody("b", 0.15)),
                         ramp=2.0)
    rng = np.random.default_rng(4)
    for _ in range(20):
        point, leader, leader_v, velocity = rng.normal(size=(4, 3))
        neighbours = rng.normal(size=12)
        ref = rows.reference(5, 0.01, point, velocity, speed_limit=2.0,
                             leader_position=leader, leader_velocity=leader_v,
                             neighbour_states=neighbours)
        distance, normal = pillar.signed_distance_gradient(point)
        normals, gaps, speeds = [normal], [distance - 0.3], [0.0]
        for position, body_v, radius in (
                (leader, leader_v, 0.25), (neighbours[0:3], neighbours[3:6],
                                           0.2),
                (neighbours[6:9], neighbours[9:12], 0.15)):
            offset = point - position
            normals.append(offset / np.linalg.norm(offset))
            gaps.append(np.linalg.norm(offset) - 0.3 - radius)
            speeds.append(normals[-1] @ body_v)
        normals = np.array(normals)
        bounds = np.array(speeds) - 2.0 * (np.array(gaps) - 0.1)
        now = normals @ velocity
        reach = now + 2.0 * 0.01 * np.arange(1, 6)[:, None]
        expected = np.minimum(bounds, np.maximum(reach, now))
        np.testing.assert_allclose(ref["clearance_normals"][0], normals,
                                   atol=1e-12)
        np.testing.assert_allclose(ref["clearance_bounds"], expected,
                                   atol=1e-12)
        assert ref["clearance_far"] == bool(np.all(bounds < -2.0))
        np.testing.assert_allclose(rows.barrier(
            point, leader, leader_v, neighbours)[2], gaps, atol=1e-12)


def _pushed_at_a_wall(max_multiplier, steps=400):
    """A quadrotor follower at rest 0.1 m (its c_min) from a wall, its
    velocity reference pushing it in at 0.5 m/s, in closed loop with its
    own prediction model: (largest slack [m/s] of the last 100 plans,
    clearance [m] at the end)."""
    from bearing_formation.systems.mpc.clearance import ClearanceRows
    from bearing_formation.systems.mpc.follower import WarmStart
    from bearing_formation.systems.mpc.quadrotor_follower import (
        QuadrotorFollowerMpc)
    wall = ObstacleSpec("wall", "box", (1.0, 0.0, 1.0), size=(0.2, 4, 4))
    rows = ClearanceRows([wall], radius=0.3, ramp=2.0,
                         max_multiplier=max_multiplier)
    mpc = QuadrotorFollowerMpc(clearance=rows, jacobian_interval=10)
    params = mpc.model.params
    state = np.zeros(12)
    state[0:3] = (0.5, 0.0, 1.0)
    bearing = mpc.desired_bearing.copy()
    message = np.zeros(13)
    message[12] = params.mass * params.gravity
    plan, warm, slack = np.zeros(mpc.qp.n + 1), WarmStart(), []
    for _ in range(steps):
        x0, p, reference = mpc.problem(state, bearing, message, 1.0)
        reference["velocity_reference"] = np.array([[0.5, 0.0, 0.0]])
        command, plan, solved, _ = mpc.step(x0, p, reference, plan, warm)
        assert solved
        slack.append(mpc.model.slack(*mpc.qp.split(plan[1:]), reference))
        x1 = mpc.model.rk4(x0[None], command[None], p, mpc.qp.h, False)[0][0]
        state[0:3] += mpc.qp.h * 0.5 * (x0[3:6] + x1[3:6])
        state[3:6], state[6:9], state[9:12] = x1[9:12], x1[3:6], x1[6:9]
        bearing = x1[0:3] / np.linalg.norm(x1[0:3])
    return max(slack[-100:]), wall.signed_distance(state[0:3]) - 0.3


def test_the_clearance_penalty_is_exact():
    # The multiplier estimates take back what the squared hinge gives up:
    # no violation left at the plan, and the follower holds its c_min.
    slack, clearance = _pushed_at_a_wall(1.0e6)
    assert slack < 1e-6
    assert clearance > 0.1 - 1e-5
    # The squared hinge alone (no multipliers) gives up about 1.6 % of the
    # 0.5 m/s push (16500 / (16500 + 1e6)) and creeps into its c_min.
    slack, clearance = _pushed_at_a_wall(0.0)
    assert 0.6 * 0.0082 < slack < 1.5 * 0.0082
    assert clearance < 0.1 - 1e-3


def test_bad_clearance_settings_raise_naming_the_value():
    from bearing_formation.systems.mpc.clearance import ClearanceRows
    with pytest.raises(ValueError, match=r"max_multiplier must be "
                       r"non-negative and finite, got -1"):
        ClearanceRows(max_multiplier=-1)
    with pytest.raises(ValueError, match=r"weight must be positive"):
        ClearanceRows(weight=0.0)
    for ramp in (-0.5, float("nan")):
        with pytest.raises(ValueError, match=r"ramp must be non-negative "
                           r"and finite, got"):
            ClearanceRows(ramp=ramp)
    from bearing_formation.systems.mpc.clearance import KnownBody
    rows = ClearanceRows(leader=KnownBody("leader", 0.3))
    with pytest.raises(ValueError, match=r"position and velocity \(3 "
                       r"entries each\), got None"):
        rows.reference(10, 0.001, np.zeros(3))


def test_projection_with_a_zero_weight_moves_the_free_entry():
    """A zero tracking weight leaves its entry free: the reference is
    moved along it alone, finite (no division by zero)."""
    from bearing_formation.systems.mpc.clearance import ClearanceRows
    normal = np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2.0)
    value = ClearanceRows.project(normal, np.array([0.5]), np.zeros(3),
                                  np.eye(3), np.array([1.0, 0.0, 1.0]))
    assert np.all(np.isfinite(value))
    # The bound n . v >= 0.5 is met by the free entry y alone.
    assert normal[0] @ value == pytest.approx(0.5, abs=1e-9)
    assert value[1] == pytest.approx(0.5 * np.sqrt(2.0), abs=1e-6)
    np.testing.assert_allclose(value[[0, 2]], 0.0, atol=1e-6)


def test_obstacle_at_the_formation_point_uses_slack_and_runs_on():
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.metrics import summarize
    # uav-uav: pushed off its leader (the thesis' overlapping start), the
    # follower slides back along its bearing into a ball that sits where
    # its formation point lies.
    data = scenario_to_dict(get_scenario("uav-uav"))
    data["obstacles"] = [{"name": "ball", "shape": "sphere",
                          "center": [-0.45, -0.45, 0.6], "radius": 0.2}]
    run = build(scenario_from_dict(data)).simulate(3.0)
    summary = summarize(run)
    entry = summary["mpc"]["uav_follower"]
    assert entry["failures"] == 0
    assert entry["clearance"]["bodies"] == ["ball", "uav_leader"]
    assert entry["clearance"]["slack_max_mps"] > 1e-3
    assert entry["clearance"]["slack_steps"] > 0
    for log in run.agents.values():
        assert np.all(np.isfinite(log.pose))
    assert summary["duration_s"] == 3.0
    assert np.isfinite(summary["agents"]["uav_follower"]["min_clearance_m"])


@pytest.mark.slow
def test_unicycle_driving_straight_at_a_pillar_goes_around_it():
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.metrics import summarize
    # ugv_1 starts 4 m behind its formation point, heading straight at it
    # (+x) with a pillar 1.2 m ahead on that line.
    data = scenario_to_dict(get_scenario("uav-ugv"))
    data["agents"][1]["position"] = [-5.0, -2.3, 0.0]
    data["obstacles"] = [dict(PILLAR, center=[-3.8, -2.25, 1.5])]
    run = build(scenario_from_dict(data)).simulate(10.0)
    summary = summarize(run)
    assert summary["collisions"] == []
    assert summary["agents"]["ugv_1"]["min_clearance_m"] >= 0.05
    assert summary["mpc"]["ugv_1"]["failures"] == 0
    pose = run.agents["ugv_1"].pose
    assert pose[0, -1] > -3.0  # past the pillar
    passing = np.abs(pose[0] + 3.8) < 0.05
    # It went round (beside the pillar by more than the two radii).
    assert np.min(np.abs(pose[1, passing] + 2.25)) > 0.1 + 0.14


def test_clearance_rows_are_on_by_default_and_false_turns_them_off():
    from bearing_formation.diagrams import scenario_io
    from bearing_formation.diagrams.build import build
    data = scenario_io.scenario_to_dict(get_scenario("uav-uav"))
    controller = data["agents"][1]["controller"]
    assert "clearance" not in controller
    rows = build(scenario_io.scenario_from_dict(data)).mpcs[
        "uav_follower"].clearance
    assert rows.bodies == ("uav_leader",) and rows.clearance == 0.1
    controller["clearance"] = False
    scenario = scenario_io.scenario_from_dict(data)
    assert build(scenario).mpcs["uav_follower"].clearance is None
    assert "clearance: false" in scenario_io.dump_scenario(scenario)
    controller["clearance"] = True
    with pytest.raises(ValueError, match=r"agents\[1\]\.controller\."
                       r"clearance: a distance"):
        scenario_io.scenario_from_dict(data)


def test_broadcast_positions_reach_every_follower_mpc():
    # Agents in their own subdiagrams: a broadcaster's pose and velocity
    # enter each follower's subdiagram as inputs, like its leader's.
    from pathlib import Path
    from pydrake.systems.analysis import Simulator
    from bearing_formation.diagrams.build import build
    from bearing_formation.diagrams.scenario_io import load_scenario
    scenario = load_scenario(Path(__file__).parents[1] / "examples" /
                             "scenarios" / "six-agents.yaml")
    broadcasters = [a.name for a in scenario.agents if a.broadcasts_position]
    assert broadcasters == ["ugv_left", "ugv_centre", "ugv_right"]
    built = build(scenario)
    simulator = Simulator(built.diagram)
    built.set_initial_conditions(simulator.get_mutable_context())
    simulator.Initialize()
    simulator.AdvanceTo(0.003)
    context = simulator.get_context()
    mpc = built.mpcs["uav_left"]
    assert mpc.clearance.bodies[1:] == tuple(broadcasters)
    states = mpc.GetInputPort("neighbour_states").Eval(
        mpc.GetMyContextFromRoot(context)).reshape(-1, 6)
    for name, state in zip(broadcasters, states):
        agent = built.agents[name].system
        agent_context = agent.GetMyContextFromRoot(context)
        np.testing.assert_allclose(
            state[0:3], agent.GetOutputPort("pose").Eval(agent_context)[0:3])
        np.testing.assert_allclose(
            state[3:6],
            agent.GetOutputPort("velocity").Eval(agent_context)[0:3])
    # A unicycle follower keeps clear of the other two, not of itself.
    assert built.mpcs["ugv_centre"].clearance.bodies[1:] == (
        "ugv_left", "ugv_right")


@pytest.mark.parametrize("far", [False, True])
def test_compiled_clearance_rows_match_their_formula(far):
    """The rows appended by the compiled kernel: s = max(0, b + o - n . q')
    and, where s > 0, the Jacobians -n . dq'/d(x, u) (numpy's formula)."""
    from bearing_formation.systems.mpc.clearance import (
        ClearanceModel, ClearanceRows, KnownBody, unicycle_point_velocity)
    from bearing_formation.systems.mpc.unicycle_follower import (
        UnicycleFollowerModel)
    rows = ClearanceRows(leader=KnownBody("l", 0.2),
                         neighbours=(KnownBody("a", 0.3),), look_ahead=0.1)
    point_velocity = unicycle_point_velocity(0.1)
    model = ClearanceModel(UnicycleFollowerModel(), rows, point_velocity,
                           [3], [0, 1])
    rng = np.random.default_rng(3)
    M, K = 6, rows.count
    x = rng.normal(size=(M, 4))
    u = rng.normal(size=(M, 2))
    base = {"bearing": x[:, :3], "input_reference": np.zeros((1, 2)),
            "leader_heading": np.zeros((1, 1)),
            "reverse_bearing": np.zeros((1, 3)),
            "bearing_scale": np.ones((1, 1))}
    normals = rng.normal(size=(1, K, 3))
    normals /= np.linalg.norm(normals, axis=2)[..., None]
    ref = dict(base, clearance_normals=normals,
               clearance_bounds=rng.normal(size=(M, K)),
               clearance_offsets=np.abs(rng.normal(size=(M, K))),
               clearance_far=far)
    r, Jx, Ju = model.stage_residuals(x, u, ref)
    r0, Jx0, Ju0 = model._model.stage_residuals(x, u, ref)
    velocity, dx, du = point_velocity(x, u)
    slack = np.zeros((M, K)) if far else np.maximum(
        ref["clearance_bounds"] + ref["clearance_offsets"]
        - velocity @ normals[0].T, 0.0)
    active = (slack > 0.0)[..., None]
    assert far or (active.any() and not active.all())
    np.testing.assert_allclose(r, np.concatenate([r0, slack], axis=1),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(Jx, np.concatenate([Jx0, -np.einsum(
        "kj,mjn->mkn", normals[0], dx) * active], axis=1), rtol=0,
        atol=1e-14)
    np.testing.assert_allclose(Ju, np.concatenate([Ju0, -np.einsum(
        "kj,mjn->mkn", normals[0], du) * active], axis=1), rtol=0,
        atol=1e-14)
    # Without Jacobians: the same residuals.
    np.testing.assert_array_equal(model.stage_residuals(x, u, ref, False)[0],
                                  r)
