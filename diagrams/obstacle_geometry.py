"""A scenario's obstacles as anchored SceneGraph geometry: drawn by any
MeshcatVisualizer on that SceneGraph (the live view and the replay) and,
registered with the proximity role, queryable by a caller's own systems
(signed distances) like any other geometry of their model.

`add_scenario` registers them for illustration only: a MultibodyPlant on
the same SceneGraph rejects contact results with geometry it does not own
("GeometryId ... not known to this plant"), so proximity is the caller's
choice (`register_obstacles(..., proximity=True)` on a SceneGraph whose
plants have no collision geometry that could touch them)."""

from pydrake.geometry import (
    Box,
    Cylinder,
    GeometryInstance,
    MakePhongIllustrationProperties,
    ProximityProperties,
    Rgba,
    Sphere,
)
from pydrake.math import RigidTransform

#: Grey, half transparent: an obstacle hides no robot behind it.
OBSTACLE_COLOUR = Rgba(0.5, 0.5, 0.5, 0.5)


def obstacle_shape(obstacle):
    """The Drake shape of an `ObstacleSpec`, about its centre (a cylinder's
    axis along z, as Drake's `Cylinder`; a box's full extents)."""
    if obstacle.shape == "sphere":
        return Sphere(obstacle.radius)
    if obstacle.shape == "cylinder":
        return Cylinder(obstacle.radius, obstacle.height)
    if obstacle.shape == "box":
        return Box(*obstacle.size)
    raise ValueError(f"obstacle {obstacle.name!r}: unknown shape "
                     f"{obstacle.shape!r}")


def register_obstacles(scene_graph, obstacles, source_name,
                       proximity=False):
    """Registers each obstacle with `scene_graph` as anchored geometry named
    "{source_name}::{obstacle name}" (the illustration role, and the
    proximity role with `proximity`) under a new source `source_name`;
    returns {obstacle name: GeometryId} (empty, and no source registered,
    without obstacles)."""
    if not obstacles:
        return {}
    source_id = scene_graph.RegisterSource(source_name)
    ids = {}
    for obstacle in obstacles:
        instance = GeometryInstance(RigidTransform(list(obstacle.center)),
                                    obstacle_shape(obstacle),
                                    f"{source_name}::{obstacle.name}")
        instance.set_illustration_properties(
            MakePhongIllustrationProperties(OBSTACLE_COLOUR.rgba))
        if proximity:
            instance.set_proximity_properties(ProximityProperties())
        ids[obstacle.name] = scene_graph.RegisterAnchoredGeometry(
            source_id, instance)
    return ids
