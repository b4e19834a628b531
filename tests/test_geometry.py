import struct

import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatVisualizer, Rgba, Role, SceneGraph
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from bearing_formation.systems.geometry import AgentGeometry
from bearing_formation.systems.quadrotor import QuadrotorParams, make_quadrotor
from bearing_formation.systems.unicycle import make_unicycle

QUADROTOR_PARTS = (["body", "heading"] + [f"arm_{k}" for k in range(4)]
                   + [f"rotor_{k}" for k in range(4)])
UNICYCLE_PARTS = ["body", "wheel_left", "wheel_right", "heading", "caster"]


def _posed_scene(quadrotor_state, unicycle_state, proximity=False):
    """A diagram of two constant states posing a quadrotor and a unicycle."""
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    sources = {}
    for name, kind, x in (("uav", "quadrotor", quadrotor_state),
                          ("ugv", "unicycle", unicycle_state)):
        source = builder.AddNamedSystem(f"{name}_state",
                                        ConstantVectorSource(x))
        sources[name] = source
        AgentGeometry.AddToBuilder(builder, source.get_output_port(),
                                   scene_graph, name, kind,
                                   proximity=proximity)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(
        scene_graph.GetMyContextFromRoot(context))
    return scene_graph, diagram, context, sources, query


def _ids_by_name(inspector):
    return {inspector.GetName(g): g for g in inspector.GetAllGeometryIds()}


def test_geometry_is_registered_with_expected_names_and_roles():
    x = np.zeros(12)
    scene_graph, *_ = _posed_scene(x, np.zeros(3), proximity=True)
    inspector = scene_graph.model_inspector()
    names = _ids_by_name(inspector)
    expected = {f"uav::{p}" for p in QUADROTOR_PARTS} \
        | {f"ugv::{p}" for p in UNICYCLE_PARTS}
    assert set(names) == expected
    assert inspector.num_frames() == 3  # the world and one per agent
    assert inspector.NumGeometriesWithRole(Role.kIllustration) == 15
    # Proximity: quadrotor body and rotors, unicycle body and wheels.
    assert inspector.NumGeometriesWithRole(Role.kProximity) == 8
    assert inspector.GetProximityProperties(names["uav::arm_0"]) is None
    frame = inspector.GetFrameId(names["uav::rotor_2"])
    assert inspector.GetName(frame) == "uav::body"


def test_rotors_sit_at_table_2_2_positions_for_tilted_yawed_state():
    rpy = np.array([0.3, -0.2, 1.1])
    p = np.array([1.0, -2.0, 3.0])
    x = np.concatenate([p, rpy, np.zeros(6)])
    scene_graph, _, _, _, query = _posed_scene(x, np.zeros(3))
    names = _ids_by_name(scene_graph.model_inspector())
    R = (RotationMatrix.MakeZRotation(rpy[2])
         @ RotationMatrix.MakeYRotation(rpy[1])
         @ RotationMatrix.MakeXRotation(rpy[0])).matrix()
    for k, (rx, ry) in enumerate(QuadrotorParams().rotor_positions):
        X_WG = query.GetPoseInWorld(names[f"uav::rotor_{k}"])
        np.testing.assert_allclose(X_WG.translation(),
                                   p + R @ [rx, ry, 0.0], atol=1e-12)
        np.testing.assert_allclose(X_WG.rotation().matrix(), R, atol=1e-12)
    # The heading marker points along the body x axis.
    X_WH = query.GetPoseInWorld(names["uav::heading"])
    np.testing.assert_allclose(X_WH.translation(), p + R @ [0.14, 0, 0],
                               atol=1e-12)


def test_unicycle_pose_is_on_the_ground_with_its_heading():
    theta = 2.5
    scene_graph, _, _, _, query = _posed_scene(
        np.zeros(12), np.array([0.4, -0.3, theta]))
    names = _ids_by_name(scene_graph.model_inspector())
    R = RotationMatrix.MakeZRotation(theta).matrix()
    left = query.GetPoseInWorld(names["ugv::wheel_left"]).translation()
    right = query.GetPoseInWorld(names["ugv::wheel_right"]).translation()
    np.testing.assert_allclose(left, [0.4, -0.3, 0.0] + R @ [0, 0.1, 0.02],
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(left - right), 0.2, atol=1e-12)
    np.testing.assert_allclose(left[2], 0.02, atol=1e-12)  # on the ground


def test_pose_output_follows_the_state():
    _, diagram, context, sources, _ = _posed_scene(np.zeros(12),
                                                   np.zeros(3))
    geometry = diagram.GetSubsystemByName("uav_geometry")
    geometry_context = geometry.GetMyContextFromRoot(context)
    for rpy in ([0, 0, 0], [0.1, 0.2, -0.3]):
        x = np.concatenate([[0.5, 0.6, 0.7], rpy, np.zeros(6)])
        geometry.get_input_port().FixValue(geometry_context, x)
        poses = geometry.get_output_port().Eval(geometry_context)
        X = poses.value(geometry.frame_id)
        assert X.IsExactlyEqualTo(RigidTransform(RollPitchYaw(rpy),
                                                 [0.5, 0.6, 0.7]))


def _meshcat_transform(meshcat, path):
    """The 4x4 transform Meshcat holds for `path` (its msgpack message ends
    with a 16-float64 array, column-major)."""
    packed = meshcat._GetPackedTransform(path)
    start = packed.index(b"\xdc\x00\x10") + 3  # array of 16
    values = [struct.unpack(">d", packed[start + 9 * k + 1:start + 9 * k + 9])
              [0] for k in range(16)]
    return np.array(values).reshape(4, 4).T


def test_meshcat_visualizer_draws_agents_of_a_short_simulation():
    meshcat = Meshcat()  # a local server: no network
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    uav = builder.AddNamedSystem("uav", make_quadrotor())
    ugv = builder.AddNamedSystem("ugv", make_unicycle())
    AgentGeometry.AddToBuilder(builder, uav.GetOutputPort("state"),
                               scene_graph, "uav", "quadrotor",
                               colour=Rgba(0.8, 0.1, 0.6, 1.0))
    AgentGeometry.AddToBuilder(builder, ugv.GetOutputPort("state"),
                               scene_graph, "ugv", "unicycle")
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    uav_context = uav.GetMyContextFromRoot(context)
    uav.GetInputPort("wrench").FixValue(uav_context, [0.0, 0.0, 0.0, 15.0])
    ugv.GetInputPort("command").FixValue(ugv.GetMyContextFromRoot(context),
                                         [0.1, 0.5])
    x0 = np.zeros(12)
    x0[:6] = [1.0, 2.0, 3.0, 0.1, -0.1, 0.5]
    uav.GetSubsystemByName("plant").GetMyMutableContextFromRoot(context) \
        .SetContinuousState(x0)
    simulator.AdvanceTo(0.1)
    diagram.ForcedPublish(context)  # periodic publishes stop at 0.094 s
    x = uav.GetOutputPort("state").Eval(uav_context)
    assert not np.allclose(x[:3], x0[:3], atol=1e-4)  # it has moved
    X = _meshcat_transform(meshcat, "/drake/visualizer/uav/body")
    expected = RigidTransform(RollPitchYaw(x[3:6]), x[:3]).GetAsMatrix4()
    np.testing.assert_allclose(X, expected, atol=1e-9)
    assert meshcat.HasPath("/drake/visualizer/ugv/body")


def test_bad_inputs_raise_value_errors_naming_them():
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    state = builder.AddSystem(ConstantVectorSource(np.zeros(3))) \
        .get_output_port()
    with pytest.raises(ValueError, match="'boat'"):
        AgentGeometry(scene_graph, "a", "boat")
    with pytest.raises(ValueError, match="name"):
        AgentGeometry(scene_graph, "", "unicycle")
    with pytest.raises(ValueError, match="colour"):
        AgentGeometry(scene_graph, "b", "unicycle", colour=(1, 0, 0, 1))
    with pytest.raises(ValueError, match="size 3, a quadrotor state has 12"):
        AgentGeometry.AddToBuilder(builder, state, scene_graph, "c",
                                   "quadrotor")
