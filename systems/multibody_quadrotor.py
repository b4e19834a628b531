"""Quadrotors as free bodies of a MultibodyPlant, driven by Drake's
``Propeller`` behind the wrench mapper of Table 2.2, with the ports and the
12-state layout of the analytic plant (``quadrotor.make_quadrotor``).

Several quadrotors share one plant: each adds a body (in a model instance
named after the agent) and a small diagram of ports to the caller's
builder; ``Finalize`` finalises the plant (unless the caller did) and wires
every agent to it, their spatial forces combined by one
``ExternallyAppliedSpatialForceMultiplexer`` into the plant's
``applied_spatial_force`` input. Usage::

    from pydrake.systems.framework import DiagramBuilder
    from bearing_formation.systems.multibody_quadrotor import (
        MultibodyQuadrotors)

    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder)  # or (builder, plant, scene_graph)
    leader = team.AddQuadrotor("uav_leader")
    follower = team.AddQuadrotor("uav_follower")
    team.Finalize()
    # leader.GetInputPort("wrench"), leader.GetOutputPort("state"), ...
    # (same names and sizes as make_quadrotor's); after Build():
    # leader.SetState(root_context, x0)  # x0 in the 12-state layout

Use it for what the analytic plant cannot meet: contact, terrain, a user's
own models in the same plant. The analytic ``QuadrotorPlant`` also
converts to Expression and keeps its yaw unwrapped; it is a Python system,
and no faster (README, "Agents in SceneGraph and in a MultibodyPlant").
"""

import dataclasses

import numpy as np
from pydrake.autodiffutils import AutoDiffXd
from pydrake.common.cpp_param import List
from pydrake.common.eigen_geometry import Quaternion_
from pydrake.common.value import Value
from pydrake.geometry import SceneGraph
from pydrake.math import (
    RigidTransform,
    RollPitchYaw,
    RollPitchYaw_,
    RotationMatrix_,
)
from pydrake.multibody.math import SpatialForce_, SpatialVelocity
from pydrake.multibody.plant import (
    AddMultibodyPlantSceneGraph,
    CoulombFriction,
    ExternallyAppliedSpatialForce_,
    ExternallyAppliedSpatialForceMultiplexer,
    MultibodyPlant,
    Propeller,
    PropellerInfo,
)
from pydrake.multibody.tree import (
    QuaternionFloatingJoint,
    RotationalInertia,
    SpatialInertia,
)
from pydrake.systems.framework import DiagramBuilder, LeafSystem_
from pydrake.systems.primitives import MatrixGain
from pydrake.systems.scalar_conversion import TemplateSystem

from bearing_formation.systems.checks import require_nonnegative
from bearing_formation.systems.geometry import (
    geometry_instance,
    quadrotor_shapes,
)
from bearing_formation.systems.quadrotor import (
    BODY_RATES,
    POSITION,
    QUADROTOR_STATE_SIZE,
    RPY,
    VELOCITY,
    QuadrotorParams,
    applied_wrench_matrix,
    make_wrench_mapper,
    pose_from_state,
    velocity_from_state,
)

FREE_BODY_STATE_SIZE = 13  # quaternion (4), p_WB (3), w_WB_W (3), v_WB_W (3)
# The converters normalise a quaternion (no symbolic form): double and
# AutoDiffXd only, so Drake finds their feedthrough without Expression.
SCALARS = [float, AutoDiffXd]


@TemplateSystem.define("FreeBodyStateConverter_", T_list=SCALARS)
def FreeBodyStateConverter_(T):

    class Impl(LeafSystem_[T]):
        """The quadrotor's 12-state from a quaternion free body's state.

        .. pydrake_system::

            name: FreeBodyStateConverter
            input_ports:
            - body_state
            output_ports:
            - state
            - pose
            - velocity

        ``body_state`` is a ``QuaternionFloatingJoint``'s ``[q, v]``:
        ``[q_WB (w, x, y, z), p_WB, w_WB_W, v_WB_W]`` (the body origin is its
        centre of mass). ``state = [p, rpy, v_world, w_body]`` with
        rpy = RollPitchYaw(R_WB), so R = Rz(psi) Ry(theta) Rx(phi), yaw in
        (-pi, pi] (the analytic plant's yaw is not wrapped), and
        w_body = R_WB^T w_WB_W. ``pose = [p, psi]``, ``velocity = [v, psi']``
        as the analytic plant's. Supports double and AutoDiffXd.
        """

        def _construct(self, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.DeclareVectorInputPort("body_state", FREE_BODY_STATE_SIZE)
            self._state = self.DeclareVectorOutputPort(
                "state", QUADROTOR_STATE_SIZE, self._calc_state)
            # pose and velocity read the (cached) state output: one
            # conversion per step however many readers there are.
            self.DeclareVectorOutputPort("pose", 4, self._calc_pose)
            self.DeclareVectorOutputPort("velocity", 4, self._calc_velocity)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, converter=converter)

        def _calc_state(self, context, output):
            z = self.get_input_port().Eval(context)
            q = z[:4] / np.sqrt(z[:4] @ z[:4])
            R_WB = RotationMatrix_[T](Quaternion_[T](q))
            rpy = RollPitchYaw_[T](R_WB).vector()
            w_B = R_WB.matrix().T @ z[7:10]
            output.SetFromVector(np.concatenate([z[4:7], rpy, z[10:13], w_B]))

        def _calc_pose(self, context, output):
            output.SetFromVector(pose_from_state(self._state.Eval(context)))

        def _calc_velocity(self, context, output):
            output.SetFromVector(
                velocity_from_state(self._state.Eval(context)))

    return Impl


FreeBodyStateConverter = FreeBodyStateConverter_[None]


@TemplateSystem.define("DisturbanceForce_", T_list=SCALARS)
def DisturbanceForce_(T):

    class Impl(LeafSystem_[T]):
        """A world-frame force at a body's origin, as a spatial force.

        .. pydrake_system::

            name: DisturbanceForce
            input_ports:
            - disturbance_force (optional)
            output_ports:
            - spatial_forces

        ``spatial_forces`` holds one ``ExternallyAppliedSpatialForce`` on
        the body (at its origin, no moment) while ``disturbance_force`` is
        connected, and none otherwise. Supports double and AutoDiffXd.
        """

        def _construct(self, body_index, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.body_index = body_index
            self.DeclareVectorInputPort("disturbance_force", 3)
            forces = Value[List[ExternallyAppliedSpatialForce_[T]]]
            self.DeclareAbstractOutputPort("spatial_forces",
                                           lambda: forces([]),
                                           self._calc_forces)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.body_index, converter=converter)

        def _calc_forces(self, context, output):
            port = self.get_input_port()
            if not port.HasValue(context):
                output.set_value([])
                return
            force = ExternallyAppliedSpatialForce_[T]()
            force.body_index = self.body_index
            force.p_BoBq_B = np.zeros(3)
            force.F_Bq_W = SpatialForce_[T](tau=np.zeros(3),
                                            f=port.Eval(context))
            output.set_value([force])

    return Impl


DisturbanceForce = DisturbanceForce_[None]


def propeller_infos(body_index, params):
    """Table 2.2's four rotors as PropellerInfo: at (x, y, 0) in the body
    frame, thrust c_f u^2 along +z, moment c_f c_tau c_i u^2 about +z
    (Propeller's moment is moment_ratio * command about the rotor's z axis,
    so the spin sign goes into moment_ratio: SPEC's tau_z row)."""
    cf, ctau = params.thrust_coefficient, params.drag_thrust_ratio
    return [PropellerInfo(body_index, RigidTransform([x, y, 0.0]),
                          thrust_ratio=cf, moment_ratio=cf * ctau * spin)
            for (x, y), spin in zip(params.rotor_positions,
                                    params.spin_directions)]


def make_multibody_quadrotor_ports(body_index, params=None,
                                   name="quadrotor"):
    """One multibody quadrotor's systems around the shared plant, as a
    Diagram with the analytic agent's ports first.

    .. pydrake_system::

        name: quadrotor
        input_ports:
        - wrench
        - disturbance_force (optional)
        - body_poses
        - body_state
        output_ports:
        - state
        - pose
        - velocity
        - applied_wrench
        - rotor_speeds_squared
        - spatial_forces

    ``wrench`` -> wrench mapper (Table 2.2, clipped) -> ``Propeller`` (four
    rotors, ``propeller_infos``) -> ``spatial_forces``, together with the
    ``DisturbanceForce``. The plant-facing ports: ``body_poses`` is the
    plant's ``body_poses`` output, ``body_state`` the state output of the
    agent's model instance, ``spatial_forces`` goes to the plant's
    ``applied_spatial_force`` input (``MultibodyQuadrotors.Finalize`` wires
    them). ``state``, ``pose``, ``velocity``: ``FreeBodyStateConverter``;
    ``applied_wrench = [tau, T]`` from the clipped rotor speeds squared.
    """
    params = (params or QuadrotorParams()).validate()
    builder = DiagramBuilder()
    mapper = builder.AddNamedSystem("wrench_mapper",
                                    make_wrench_mapper(params))
    propellers = builder.AddNamedSystem(
        "propellers", Propeller(propeller_infos(body_index, params)))
    disturbance = builder.AddNamedSystem("disturbance",
                                         DisturbanceForce(body_index))
    forces = builder.AddNamedSystem(
        "spatial_forces", ExternallyAppliedSpatialForceMultiplexer(2))
    converter = builder.AddNamedSystem("state_converter",
                                       FreeBodyStateConverter())
    wrench = builder.AddNamedSystem(
        "applied_wrench", MatrixGain(applied_wrench_matrix(params)))
    rotors = mapper.GetOutputPort("rotor_speeds_squared")
    builder.Connect(rotors, propellers.get_command_input_port())
    builder.Connect(rotors, wrench.get_input_port())
    builder.Connect(propellers.get_spatial_forces_output_port(),
                    forces.get_input_port(0))
    builder.Connect(disturbance.get_output_port(), forces.get_input_port(1))
    builder.ExportInput(mapper.GetInputPort("wrench"), "wrench")
    builder.ExportInput(disturbance.get_input_port(), "disturbance_force")
    builder.ExportInput(propellers.get_body_poses_input_port(), "body_poses")
    builder.ExportInput(converter.get_input_port(), "body_state")
    for port in ("state", "pose", "velocity"):
        builder.ExportOutput(converter.GetOutputPort(port), port)
    builder.ExportOutput(wrench.get_output_port(), "applied_wrench")
    builder.ExportOutput(rotors, "rotor_speeds_squared")
    builder.ExportOutput(forces.get_output_port(), "spatial_forces")
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram


@dataclasses.dataclass
class MultibodyQuadrotor:
    """Handles of one quadrotor in a shared MultibodyPlant."""

    name: str
    params: QuadrotorParams
    plant: MultibodyPlant
    model_instance: object  # ModelInstanceIndex
    body: object  # RigidBody, origin at the centre of mass
    joint: QuaternionFloatingJoint
    system: object  # the Diagram of make_multibody_quadrotor_ports

    def GetInputPort(self, name):
        return self.system.GetInputPort(name)

    def GetOutputPort(self, name):
        return self.system.GetOutputPort(name)

    def GetMyContextFromRoot(self, root_context):
        return self.system.GetMyContextFromRoot(root_context)

    def SetState(self, context, x):
        """Sets the body's pose and velocity in the root `context` from a
        12-state ``[p, rpy, v_world, w_body]``."""
        x = np.asarray(x, dtype=float)
        if x.shape != (QUADROTOR_STATE_SIZE,) or not np.all(np.isfinite(x)):
            raise ValueError(
                f"x must be {QUADROTOR_STATE_SIZE} finite numbers, got {x!r}")
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        R_WB = RollPitchYaw(x[RPY]).ToRotationMatrix()
        self.plant.SetFreeBodyPose(plant_context, self.body,
                                   RigidTransform(R_WB, x[POSITION]))
        self.plant.SetFreeBodySpatialVelocity(
            context=plant_context, body=self.body,
            V_JpJc=SpatialVelocity(w=R_WB.matrix() @ x[BODY_RATES],
                                   v=x[VELOCITY]))


class MultibodyQuadrotors:
    """Adds quadrotors to one MultibodyPlant and wires them at Finalize.

    `plant` (and its `scene_graph`) are the caller's, or, if `plant` is
    None, are created with ``AddMultibodyPlantSceneGraph(builder,
    time_step)`` (continuous by default, like the analytic plant; Drake
    recommends a discrete plant, e.g. 1e-3 s, for contact). When the plant
    is registered with a SceneGraph, each quadrotor's primitives
    (``geometry.quadrotor_shapes``) are registered on its body for
    illustration, and with `proximity=True` its body and rotor discs also
    collide (with terrain, the caller's models and each other). It is off
    by default: the thesis' uav-uav starts the two quadrotors 0.155 m
    apart, inside each other's 0.16-m bodies, and contact would throw them
    apart at the first step.
    """

    def __init__(self, builder, plant=None, scene_graph=None, time_step=0.0):
        require_nonnegative("time_step", time_step)
        if plant is None:
            if scene_graph is not None:
                raise ValueError(
                    "scene_graph given without its plant: pass both or "
                    "neither")
            plant, scene_graph = AddMultibodyPlantSceneGraph(builder,
                                                             time_step)
        elif not isinstance(plant, MultibodyPlant):
            raise ValueError(f"plant must be a MultibodyPlant, got {plant!r}")
        if scene_graph is not None and not isinstance(scene_graph,
                                                      SceneGraph):
            raise ValueError(
                f"scene_graph must be a SceneGraph, got {scene_graph!r}")
        self.builder = builder
        self.plant = plant
        self.scene_graph = scene_graph
        self.agents = {}
        self.multiplexer = None

    def AddQuadrotor(self, name, params=None, colour=None, proximity=False,
                     builder=None):
        """Adds a free body named 'body' in a new model instance `name`, and
        the agent's port diagram, named `name`, to the builder (or to
        `builder`, e.g. the agent's own subdiagram's: then set the
        handle's `system` to that subdiagram, exporting the port diagram's
        ports by name, before Finalize); returns its MultibodyQuadrotor.
        Call before Finalize."""
        plant = self.plant
        if self.multiplexer is not None or plant.is_finalized():
            raise ValueError(
                f"cannot add quadrotor {name!r}: the plant is finalized")
        if not isinstance(name, str) or not name:
            raise ValueError(f"name must be a non-empty string, got {name!r}")
        if name in self.agents or plant.HasModelInstanceNamed(name):
            raise ValueError(f"a model instance named {name!r} exists")
        params = (params or QuadrotorParams()).validate()
        gravity = plant.gravity_field().gravity_vector()
        if not np.allclose(gravity, [0.0, 0.0, -params.gravity],
                           rtol=0.0, atol=1e-12):
            raise ValueError(
                f"params.gravity = {params.gravity} disagrees with the "
                f"plant's gravity vector {gravity}")
        instance = plant.AddModelInstance(name)
        body = plant.AddRigidBody("body", instance,
                                  SpatialInertia.MakeFromCentralInertia(
                                      params.mass, np.zeros(3),
                                      RotationalInertia(*params.inertia)))
        joint = plant.AddJoint(QuaternionFloatingJoint(
            "floating", plant.world_frame(), body.body_frame()))
        if plant.geometry_source_is_registered():
            for item in quadrotor_shapes(params, colour):
                plant.RegisterVisualGeometry(
                    body, geometry_instance(item, item.name))
                if proximity and item.proximity:
                    plant.RegisterCollisionGeometry(
                        body, item.X_BG, item.shape, item.name,
                        CoulombFriction(1.0, 1.0))
        system = (builder or self.builder).AddNamedSystem(
            name, make_multibody_quadrotor_ports(body.index(), params, name))
        agent = MultibodyQuadrotor(name, params, plant, instance, body, joint,
                                   system)
        self.agents[name] = agent
        return agent

    def Finalize(self, extra_spatial_forces=()):
        """Finalises the plant unless the caller did, connects every agent
        to it and their `spatial_forces` (and the `extra_spatial_forces`
        OutputPorts, if any) through one
        ``ExternallyAppliedSpatialForceMultiplexer`` named
        'quadrotor_spatial_forces' into the plant's applied_spatial_force
        input; returns the agents by name."""
        if self.multiplexer is not None:
            raise ValueError("MultibodyQuadrotors.Finalize called twice")
        if not self.agents:
            raise ValueError("no quadrotor added before Finalize")
        plant, builder = self.plant, self.builder
        if not plant.is_finalized():
            plant.Finalize()
        sources = [agent.GetOutputPort("spatial_forces")
                   for agent in self.agents.values()]
        sources += list(extra_spatial_forces)
        self.multiplexer = builder.AddNamedSystem(
            "quadrotor_spatial_forces",
            ExternallyAppliedSpatialForceMultiplexer(len(sources)))
        for k, port in enumerate(sources):
            builder.Connect(port, self.multiplexer.get_input_port(k))
        builder.Connect(self.multiplexer.get_output_port(),
                        plant.get_applied_spatial_force_input_port())
        for agent in self.agents.values():
            builder.Connect(plant.get_body_poses_output_port(),
                            agent.GetInputPort("body_poses"))
            builder.Connect(plant.get_state_output_port(agent.model_instance),
                            agent.GetInputPort("body_state"))
        return dict(self.agents)
