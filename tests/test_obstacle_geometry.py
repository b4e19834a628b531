"""Obstacles as anchored SceneGraph geometry (issue 15)."""

import numpy as np
import pytest
from pydrake.geometry import Role, SceneGraph
from pydrake.systems.framework import DiagramBuilder

from bearing_formation import add_scenario
from bearing_formation.diagrams.library import get_scenario
from bearing_formation.diagrams.obstacle_geometry import (
    obstacle_shape,
    register_obstacles,
)
from bearing_formation.diagrams.scenario import ObstacleSpec

OBSTACLES = (
    ObstacleSpec(name="ball", shape="sphere", center=(1.0, 0.0, 1.0),
                 radius=0.2),
    ObstacleSpec(name="pillar", shape="cylinder", center=(-1.0, 0.5, 1.5),
                 radius=0.1, height=3.0),
    ObstacleSpec(name="crate", shape="box", center=(0.0, -2.0, 0.25),
                 size=(0.4, 0.6, 0.5)),
)


def _scene(obstacles, proximity=True):
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    ids = register_obstacles(scene_graph, obstacles, "obstacles",
                             proximity=proximity)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(
        scene_graph.GetMyContextFromRoot(context))
    return scene_graph, ids, query


def test_each_obstacle_is_anchored_with_both_roles_and_its_shape():
    scene_graph, ids, _ = _scene(OBSTACLES)
    inspector = scene_graph.model_inspector()
    assert sorted(ids) == ["ball", "crate", "pillar"]
    for obstacle in OBSTACLES:
        gid = ids[obstacle.name]
        assert inspector.GetName(gid) == f"obstacles::{obstacle.name}"
        assert inspector.GetFrameId(gid) == inspector.world_frame_id()
        for role in (Role.kIllustration, Role.kProximity):
            assert inspector.GetProperties(gid, role) is not None
        np.testing.assert_allclose(
            inspector.GetPoseInFrame(gid).translation(), obstacle.center)
    shape = inspector.GetShape(ids["crate"])
    np.testing.assert_allclose([shape.width(), shape.depth(),
                                shape.height()], [0.4, 0.6, 0.5])
    assert inspector.GetShape(ids["pillar"]).length() == 3.0


def test_scene_graph_distances_are_the_scenarios_signed_distances():
    # What the MPC's clearance rows and the summary use is what a caller's
    # own systems would query from SceneGraph.
    _, ids, query = _scene(OBSTACLES)
    points = np.array([[1.5, 0.1, 1.2], [-1.0, 0.9, 2.0],
                       [0.1, -1.2, 0.3], [0.05, -2.0, 0.25]])
    for point in points:
        by_id = {d.id_G: d.distance
                 for d in query.ComputeSignedDistanceToPoint(point)}
        for obstacle in OBSTACLES:
            assert by_id[ids[obstacle.name]] == pytest.approx(
                float(obstacle.signed_distance(point)), abs=1e-9)


def test_no_obstacles_registers_no_source():
    scene_graph, ids, _ = _scene(())
    assert ids == {}
    assert scene_graph.model_inspector().num_sources() == 1  # SceneGraph's


def test_add_scenario_puts_the_scenarios_obstacles_in_the_scene_graph():
    builder = DiagramBuilder()
    ports = add_scenario(builder, get_scenario("team-obstacles"),
                         prefix="lab_", scene_graph=True)
    inspector = ports.scene_graph.model_inspector()
    ids = {inspector.GetName(g): g for g in inspector.GetAllGeometryIds()}
    for name in ("lab_obstacles::pillar_1", "lab_obstacles::pillar_2"):
        # Drawn, never in contact with a caller's MultibodyPlant.
        assert inspector.GetProperties(ids[name], Role.kIllustration)
        assert inspector.GetProperties(ids[name], Role.kProximity) is None


def test_illustration_only_unless_proximity_is_asked_for():
    scene_graph, ids, _ = _scene(OBSTACLES, proximity=False)
    inspector = scene_graph.model_inspector()
    for gid in ids.values():
        assert inspector.GetProperties(gid, Role.kProximity) is None
        assert inspector.GetProperties(gid, Role.kIllustration) is not None


def test_an_unknown_shape_is_named_in_the_error():
    bad = ObstacleSpec.__new__(ObstacleSpec)
    object.__setattr__(bad, "name", "blob")
    object.__setattr__(bad, "shape", "torus")
    with pytest.raises(ValueError, match="blob.*torus"):
        obstacle_shape(bad)
