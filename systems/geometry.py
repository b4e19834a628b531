"""SceneGraph geometry of the agents: a quadrotor (body, four arms, four
rotors at Table 2.2's positions, heading marker) or a unicycle (body, two
wheels, heading marker), drawn from Drake primitives only and posed every
step from the agent's state, like Drake's ``QuadrotorGeometry`` (which
downloads meshes and so fails offline).

Usage, with the analytic plants of ``quadrotor.py`` and ``unicycle.py``::

    from pydrake.geometry import Meshcat, MeshcatVisualizer, SceneGraph
    from pydrake.systems.framework import DiagramBuilder
    from bearing_formation.systems.geometry import AgentGeometry
    from bearing_formation.systems.quadrotor import make_quadrotor

    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    uav = builder.AddNamedSystem("uav", make_quadrotor())
    AgentGeometry.AddToBuilder(builder, uav.GetOutputPort("state"),
                               scene_graph, "uav", "quadrotor")
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, Meshcat())

Roles: every geometry has the illustration role. With ``proximity=True``
the bodies, rotors and wheels (not the thin arms and markers) also get the
proximity role, for signed-distance queries between agents and the scene.
It is off by default: these frames belong to no ``MultibodyPlant``, and a
plant that computes contact in the same ``SceneGraph`` stops at them
("geometry_query input port receives contact results from SceneGraph that
involve GeometryId ..., but that ID is not known to this plant"; checked in
pydrake 1.51, continuous and discrete). The multibody quadrotor
(``multibody_quadrotor.py``) registers the same shapes on its own body,
where contact is the plant's business.
"""

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Cylinder,
    FramePoseVector,
    GeometryFrame,
    GeometryInstance,
    MakePhongIllustrationProperties,
    ProximityProperties,
    Rgba,
    Shape,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.quadrotor import (
    POSITION,
    QUADROTOR_STATE_SIZE,
    RPY,
    QuadrotorParams,
)
from bearing_formation.systems.unicycle import (
    UNICYCLE_STATE_SIZE,
    UnicycleParams,
)

KINDS = ("quadrotor", "unicycle")
STATE_SIZES = {"quadrotor": QUADROTOR_STATE_SIZE,
               "unicycle": UNICYCLE_STATE_SIZE}
DEFAULT_COLOURS = {"quadrotor": Rgba(0.12, 0.47, 0.71, 1.0),
                   "unicycle": Rgba(1.0, 0.5, 0.05, 1.0)}
ROTOR_RADIUS = 0.07  # [m] a disc per rotor; neighbours are 0.26 m apart
_DARK = Rgba(0.2, 0.2, 0.2, 0.9)
_MARKER = Rgba(0.9, 0.1, 0.1, 1.0)


@dataclasses.dataclass(frozen=True)
class AgentShape:
    """One primitive of an agent, posed in the agent's body frame B."""

    name: str  # unique within the agent
    shape: Shape
    X_BG: RigidTransform
    colour: Rgba
    proximity: bool  # also a proximity geometry when asked for


def quadrotor_shapes(params=None, colour=None):
    """The quadrotor's primitives in its body frame (origin at the centre of
    mass, rotor discs centred on Table 2.2's rotor positions at z = 0)."""
    params = (params or QuadrotorParams()).validate()
    colour = colour or DEFAULT_COLOURS["quadrotor"]
    shapes = [AgentShape("body", Box(0.16, 0.16, 0.05), RigidTransform(),
                         colour, True)]
    for k, (x, y) in enumerate(params.rotor_positions):
        shapes.append(AgentShape(
            f"arm_{k}", Box(np.hypot(x, y), 0.015, 0.015),
            RigidTransform(RotationMatrix.MakeZRotation(np.arctan2(y, x)),
                           [x / 2, y / 2, -0.0125]),
            colour, False))
        shapes.append(AgentShape(
            f"rotor_{k}", Cylinder(ROTOR_RADIUS, 0.01),
            RigidTransform([x, y, 0.0]), _DARK, True))
    shapes.append(AgentShape("heading", Box(0.12, 0.02, 0.02),
                             RigidTransform([0.14, 0.0, 0.0]), _MARKER, False))
    return shapes


def unicycle_shapes(params=None, colour=None):
    """The unicycle's primitives in its body frame (origin on the ground
    between the wheels, x forward)."""
    params = (params or UnicycleParams()).validate()
    colour = colour or DEFAULT_COLOURS["unicycle"]
    r, d = params.wheel_radius, params.wheel_distance
    body_height = r + 0.03
    shapes = [AgentShape("body", Box(0.18, 0.12, 0.05),
                         RigidTransform([0.0, 0.0, body_height]), colour,
                         True)]
    for side, y in (("left", d / 2), ("right", -d / 2)):
        shapes.append(AgentShape(
            f"wheel_{side}", Cylinder(r, 0.015),
            RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2),
                           [0.0, y, r]),
            Rgba(0.1, 0.1, 0.1, 1.0), True))
    shapes.append(AgentShape("heading", Box(0.1, 0.02, 0.02),
                             RigidTransform([0.14, 0.0, body_height]),
                             _MARKER, False))
    shapes.append(AgentShape("caster", Sphere(0.01),
                             RigidTransform([0.07, 0.0, 0.01]), _DARK, False))
    return shapes


def agent_shapes(kind, params=None, colour=None):
    """The primitives of an agent of `kind` ('quadrotor' or 'unicycle')."""
    if kind == "quadrotor":
        return quadrotor_shapes(params, colour)
    if kind == "unicycle":
        return unicycle_shapes(params, colour)
    raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def geometry_instance(item, name, proximity=False):
    """A GeometryInstance of `item` named `name` with the illustration role
    (and proximity, when asked and the item has it)."""
    instance = GeometryInstance(item.X_BG, item.shape, name)
    instance.set_illustration_properties(MakePhongIllustrationProperties(
        item.colour.rgba))
    if proximity and item.proximity:
        instance.set_proximity_properties(ProximityProperties())
    return instance


def body_pose(kind, x):
    """X_WB of an agent of `kind` from its state `x` (12 or 3 entries)."""
    if kind == "quadrotor":
        return RigidTransform(RollPitchYaw(x[RPY]), x[POSITION])
    return RigidTransform(RotationMatrix.MakeZRotation(x[2]),
                          [x[0], x[1], 0.0])


class AgentGeometry(LeafSystem):
    """Poses one agent's geometry in a SceneGraph from the agent's state.

    .. pydrake_system::

        name: AgentGeometry
        input_ports:
        - state
        output_ports:
        - geometry_pose

    ``state`` is the agent plant's state: the quadrotor's 12 states
    ``[p, rpy, v, w]`` (full attitude, R = Rz(psi) Ry(theta) Rx(phi)) or
    the unicycle's ``[x, y, theta]`` (at z = 0, yaw theta).
    ``geometry_pose`` is a ``FramePoseVector`` with the pose of the agent's
    one frame, ``<name>::body``; connect it to the SceneGraph's source pose
    port (``AddToBuilder`` does). The constructor registers a source named
    `name`, the frame and the shapes of ``agent_shapes(kind)``, each named
    ``<name>::<shape>`` (``uav::rotor_0``). Double only.
    """

    def __init__(self, scene_graph, name, kind, params=None, colour=None,
                 proximity=False):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"name must be a non-empty string, got {name!r}")
        if colour is not None and not isinstance(colour, Rgba):
            raise ValueError(f"colour must be a pydrake Rgba, got {colour!r}")
        self.set_name(f"{name}_geometry")
        self.kind = kind
        shapes = agent_shapes(kind, params, colour)
        self.source_id = scene_graph.RegisterSource(name)
        self.frame_id = scene_graph.RegisterFrame(
            self.source_id, GeometryFrame(f"{name}::body"))
        self.geometry_ids = {
            item.name: scene_graph.RegisterGeometry(
                self.source_id, self.frame_id,
                geometry_instance(item, f"{name}::{item.name}", proximity))
            for item in shapes}
        self.DeclareVectorInputPort("state", STATE_SIZES[kind])
        self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()),
            self._calc_pose)

    def _calc_pose(self, context, output):
        x = self.get_input_port().Eval(context)
        output.get_mutable_value().set_value(self.frame_id,
                                             body_pose(self.kind, x))

    @staticmethod
    def AddToBuilder(builder, state_port, scene_graph, name, kind,
                     params=None, colour=None, proximity=False):
        """Adds an AgentGeometry named '<name>_geometry' to `builder`,
        connects `state_port` to it and its pose to `scene_graph`; returns
        the AgentGeometry. `state_port` must carry the 12-state of a
        quadrotor or the 3-state of a unicycle, as `kind` says."""
        if kind in STATE_SIZES and state_port.size() != STATE_SIZES[kind]:
            raise ValueError(
                f"state_port {state_port.get_name()!r} has size "
                f"{state_port.size()}, a {kind} state has "
                f"{STATE_SIZES[kind]}")
        geometry = builder.AddSystem(AgentGeometry(
            scene_graph, name, kind, params, colour, proximity))
        builder.Connect(state_port, geometry.get_input_port())
        builder.Connect(geometry.get_output_port(),
                        scene_graph.get_source_pose_port(geometry.source_id))
        return geometry
