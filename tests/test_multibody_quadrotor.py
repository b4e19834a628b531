import importlib.util
import pathlib
import re

import numpy as np
import pytest
from pydrake.geometry import Box, Role, SceneGraph
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.systems.analysis import (
    ApplySimulatorConfig,
    Simulator,
    SimulatorConfig,
)
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from bearing_formation.systems.multibody_quadrotor import (
    MultibodyQuadrotors,
    make_multibody_quadrotor_ports,
)
from bearing_formation.systems.quadrotor import QuadrotorParams, make_quadrotor

HOVER = QuadrotorParams().hover_thrust
# Hover plus small asymmetric torques and thrust steps ([tau, T], N m and N).
WRENCH_STEPS = np.array([[0.002, -0.001, 0.0005, HOVER + 0.2],
                         [-0.003, 0.002, -0.001, HOVER - 0.1],
                         [0.001, 0.001, 0.002, HOVER + 0.05],
                         [0.001, 0.001, 0.002, HOVER + 0.05]]).T
X0 = np.array([0.0, 0.0, 1.0, 0.1, -0.05, 0.2, 0.1, 0.0, -0.05,
               0.02, -0.01, 0.03])
TIGHT = SimulatorConfig(integration_scheme="runge_kutta5", accuracy=1e-12,
                        use_error_control=True, max_step_size=0.01)


def _ports(system):
    inputs = [(system.get_input_port(i).get_name(),
               system.get_input_port(i).size())
              for i in range(system.num_input_ports())]
    outputs = [(system.get_output_port(i).get_name(),
                system.get_output_port(i).size())
               for i in range(system.num_output_ports())]
    return inputs, outputs


def _run(kind, wrench=None, disturbance=None, x0=X0, times=(2.0,)):
    """Simulates one quadrotor of `kind` with tight error control; returns
    its 12-state at `times`."""
    builder = DiagramBuilder()
    if wrench is None:
        wrench = PiecewisePolynomial.ZeroOrderHold([0.0, 0.5, 1.0, 2.0],
                                                   WRENCH_STEPS)
    source = builder.AddNamedSystem("wrench", TrajectorySource(wrench))
    if kind == "analytic":
        uav = builder.AddNamedSystem("uav", make_quadrotor())
    else:
        team = MultibodyQuadrotors(builder)
        uav = team.AddQuadrotor("uav")
        team.Finalize()
    builder.Connect(source.get_output_port(), uav.GetInputPort("wrench"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    if kind == "analytic":
        uav.GetSubsystemByName("plant").GetMyMutableContextFromRoot(
            context).SetContinuousState(x0)
    else:
        uav.SetState(context, x0)
    uav_context = uav.GetMyContextFromRoot(context)
    if disturbance is not None:
        uav.GetInputPort("disturbance_force").FixValue(uav_context,
                                                       disturbance)
    simulator = Simulator(diagram, context)
    ApplySimulatorConfig(TIGHT, simulator)
    states = []
    for t in times:
        simulator.AdvanceTo(t)
        states.append(uav.GetOutputPort("state").Eval(uav_context).copy())
    return np.array(states)


def test_multibody_and_analytic_quadrotors_agree_over_two_seconds():
    times = np.arange(0.1, 2.0 + 1e-9, 0.1)
    analytic = _run("analytic", times=times)
    multibody = _run("multibody", times=times)
    # Measured: 3.1e-10 (RK5, accuracy 1e-12); 1.1e-6 at accuracy 1e-8.
    np.testing.assert_allclose(multibody, analytic, rtol=0.0, atol=1e-6)
    # The run exercises attitude, not only hover: roll, pitch, yaw moved.
    assert np.all(np.abs(analytic[-1, 3:6] - X0[3:6]) > 1e-3)


def test_disturbance_force_matches_the_analytic_plant():
    hover = PiecewisePolynomial(np.array([0.0, 0.0, 0.0, HOVER]))
    force = np.array([0.3, -0.2, 0.1])
    analytic = _run("analytic", hover, force, times=(0.5,))
    multibody = _run("multibody", hover, force, times=(0.5,))
    np.testing.assert_allclose(multibody, analytic, rtol=0.0, atol=1e-8)
    # Without rotation the force alone accelerates the body: p += f t^2 / 2m.
    still = np.concatenate([[0.0, 0.0, 1.0], np.zeros(9)])
    pushed = _run("multibody", hover, force, x0=still, times=(0.5,))[0]
    np.testing.assert_allclose(pushed[:3], still[:3] + force * 0.125 / 1.5,
                               atol=1e-9)


def test_ports_have_the_analytic_agents_names_and_sizes():
    analytic_inputs, analytic_outputs = _ports(make_quadrotor())
    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder)
    uav = team.AddQuadrotor("uav")
    inputs, outputs = _ports(uav.system)
    # The analytic agent's ports come first, at the same indices.
    assert inputs[:len(analytic_inputs)] == analytic_inputs
    assert outputs[:len(analytic_outputs)] == analytic_outputs
    assert inputs[len(analytic_inputs):] == [("body_poses", 0),
                                             ("body_state", 13)]
    assert outputs[len(analytic_outputs):] == [("spatial_forces", 0)]
    assert uav.system.get_name() == "uav"


def test_propeller_wrench_is_the_spec_force_matrix():
    params = QuadrotorParams()
    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(0.0))
    body = plant.AddRigidBody("body")
    ports = make_multibody_quadrotor_ports(body.index(), params)
    context = ports.CreateDefaultContext()
    u2 = np.array([6.1e5, 6.4e5, 6.6e5, 6.9e5])  # tau_z != 0
    wrench = params.force_matrix() @ u2  # [T, tau_x, tau_y, tau_z]
    ports.GetInputPort("wrench").FixValue(
        context, np.append(wrench[1:], wrench[0]))
    propellers = ports.GetSubsystemByName("propellers")
    propellers_context = propellers.GetMyMutableContextFromRoot(context)
    propellers.get_body_poses_input_port().FixValue(
        propellers_context, [RigidTransform(), RigidTransform()])
    np.testing.assert_allclose(
        ports.GetOutputPort("rotor_speeds_squared").Eval(context), u2,
        rtol=1e-9)
    total_force, total_moment = np.zeros(3), np.zeros(3)
    for force in ports.GetOutputPort("spatial_forces").Eval(context):
        assert force.body_index == body.index()
        f, tau = force.F_Bq_W.translational(), force.F_Bq_W.rotational()
        total_force += f
        total_moment += tau + np.cross(force.p_BoBq_B, f)
    np.testing.assert_allclose(total_force, [0, 0, wrench[0]], rtol=1e-12)
    np.testing.assert_allclose(total_moment, wrench[1:], rtol=1e-9,
                               atol=1e-15)
    np.testing.assert_allclose(
        ports.GetOutputPort("applied_wrench").Eval(context),
        np.append(wrench[1:], wrench[0]), rtol=1e-9, atol=1e-15)
    assert abs(wrench[3]) > 1e-3  # the spin signs matter here


def test_two_quadrotors_share_one_plant_and_move_independently():
    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder)
    still = team.AddQuadrotor("uav_1")
    climbing = team.AddQuadrotor("uav_2")
    agents = team.Finalize()
    assert list(agents) == ["uav_1", "uav_2"]
    assert team.plant.num_bodies() == 3  # the world and two quadrotors
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    x1 = np.concatenate([[0.0, 0.0, 1.0, 0.0, 0.0, 0.4], np.zeros(6)])
    x2 = np.concatenate([[1.0, 0.0, 1.0], np.zeros(9)])
    still.SetState(context, x1)
    climbing.SetState(context, x2)
    thrust = HOVER + 1.5
    still.GetInputPort("wrench").FixValue(
        still.GetMyContextFromRoot(context), [0, 0, 0, HOVER])
    climbing.GetInputPort("wrench").FixValue(
        climbing.GetMyContextFromRoot(context), [0, 0, 0, thrust])
    simulator = Simulator(diagram, context)
    ApplySimulatorConfig(TIGHT, simulator)
    simulator.AdvanceTo(1.0)
    x1_end = still.GetOutputPort("state").Eval(
        still.GetMyContextFromRoot(context))
    x2_end = climbing.GetOutputPort("state").Eval(
        climbing.GetMyContextFromRoot(context))
    np.testing.assert_allclose(x1_end, x1, atol=1e-9)
    climb = (thrust - HOVER) / 1.5 / 2.0  # a t^2 / 2 at t = 1 s
    expected = x2.copy()
    expected[2] += climb
    expected[8] = 2.0 * climb
    np.testing.assert_allclose(x2_end, expected, atol=1e-9)


def test_geometry_is_registered_on_each_body():
    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder)
    team.AddQuadrotor("uav_1", proximity=True)
    team.AddQuadrotor("uav_2")
    team.Finalize()
    inspector = team.scene_graph.model_inspector()
    names = {}
    for role in (Role.kIllustration, Role.kProximity):
        names[role] = sorted(
            inspector.GetName(g)
            for g in inspector.GetAllGeometryIds(role))
    assert len(names[Role.kIllustration]) == 20  # 10 shapes each
    assert "uav_2::rotor_3" in names[Role.kIllustration]
    assert names[Role.kProximity] == ["uav_1::body"] + [
        f"uav_1::rotor_{k}" for k in range(4)]


def test_a_quadrotor_with_proximity_geometry_lands_on_the_ground():
    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder, time_step=1e-3)
    plant = team.plant
    plant.RegisterCollisionGeometry(
        plant.world_body(), RigidTransform([0.0, 0.0, -0.5]),
        Box(4.0, 4.0, 1.0), "ground", CoulombFriction(1.0, 1.0))
    uav = team.AddQuadrotor("uav", proximity=True)
    team.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    uav.SetState(context, np.concatenate([[0.0, 0.0, 0.2], np.zeros(9)]))
    uav.GetInputPort("wrench").FixValue(uav.GetMyContextFromRoot(context),
                                        np.zeros(4))  # rotors off: it drops
    Simulator(diagram, context).AdvanceTo(1.0)
    x = uav.GetOutputPort("state").Eval(uav.GetMyContextFromRoot(context))
    # It rests on its body box (half height 0.025 m) where free fall would
    # have taken it 4.7 m below the ground (point contact leaves it rocking
    # at 0.04 rad/s: only the linear velocity is near zero).
    np.testing.assert_allclose(x[2], 0.025, atol=2e-3)
    np.testing.assert_allclose(x[6:9], np.zeros(3), atol=1e-2)


def test_the_diagram_converts_to_autodiff():
    builder = DiagramBuilder()
    team = MultibodyQuadrotors(builder)
    team.AddQuadrotor("uav")
    team.Finalize()
    diagram = builder.Build().ToAutoDiffXd()
    uav = diagram.GetSubsystemByName("uav")
    context = diagram.CreateDefaultContext()
    uav.GetInputPort("wrench").FixValue(uav.GetMyContextFromRoot(context),
                                        np.array([0.0, 0.0, 0.0, HOVER]))
    state = uav.GetOutputPort("state").Eval(uav.GetMyContextFromRoot(context))
    assert state.shape == (12,)


def test_bad_inputs_raise_value_errors_naming_them():
    builder = DiagramBuilder()
    with pytest.raises(ValueError, match="plant must be a MultibodyPlant"):
        MultibodyQuadrotors(builder, plant="plant")
    with pytest.raises(ValueError, match="scene_graph given without"):
        MultibodyQuadrotors(builder, scene_graph=SceneGraph())
    with pytest.raises(ValueError, match="time_step must be non-negative"):
        MultibodyQuadrotors(builder, time_step=-1e-3)
    team = MultibodyQuadrotors(builder)
    with pytest.raises(ValueError, match="no quadrotor"):
        MultibodyQuadrotors(DiagramBuilder()).Finalize()
    with pytest.raises(ValueError, match="params.gravity = 9.8 "):
        team.AddQuadrotor("uav", QuadrotorParams(gravity=9.8))
    with pytest.raises(ValueError, match="mass"):
        team.AddQuadrotor("uav", QuadrotorParams(mass=-1.0))
    with pytest.raises(ValueError, match="name"):
        team.AddQuadrotor("")
    uav = team.AddQuadrotor("uav")
    with pytest.raises(ValueError, match="'uav' exists"):
        team.AddQuadrotor("uav")
    team.Finalize()
    with pytest.raises(ValueError, match="plant is finalized"):
        team.AddQuadrotor("late")
    with pytest.raises(ValueError, match="Finalize called twice"):
        team.Finalize()
    context = builder.Build().CreateDefaultContext()
    with pytest.raises(ValueError, match="12 finite numbers"):
        uav.SetState(context, np.zeros(13))
    with pytest.raises(ValueError, match="12 finite numbers"):
        uav.SetState(context, np.full(12, np.nan))


ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_readme_example_flies_the_multibody_quadrotor_beside_a_unicycle():
    blocks = re.findall(r"```python\n(.*?)```",
                        (ROOT / "README.md").read_text(), re.S)
    code = next(b for b in blocks if "MultibodyQuadrotors" in b)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    uav, ugv, context = (namespace[k] for k in ("uav", "ugv", "context"))
    x = uav.GetOutputPort("state").Eval(uav.GetMyContextFromRoot(context))
    # Hover thrust with tau_z = 0.01 N m: yaw = tau_z t^2 / (2 J_zz).
    np.testing.assert_allclose(x[:3], [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(x[5], 0.01 / (2 * 0.055225), rtol=1e-6)
    pose = ugv.GetOutputPort("pose").Eval(ugv.GetMyContextFromRoot(context))
    assert pose[0] > 0.1  # the unicycle drove off
    assert namespace["meshcat"].HasPath("/drake/visualizer/ugv/body")


def test_plant_comparison_example_runs_and_the_plants_agree():
    spec = importlib.util.spec_from_file_location(
        "compare_quadrotor_plants",
        ROOT / "examples" / "compare_quadrotor_plants.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    result = example.compare(duration=0.05, agents=2)
    assert result["agents"] == 2
    assert result["multibody_over_analytic"] > 0
    # Same RK3 steps on different coordinates (rpy against a quaternion).
    assert result["max_state_difference"] < 1e-9
