"""Faults (issue 16): scenario data, the injectors, the followers' handling,
the summary, the attitude guards."""

import numpy as np
import pytest
import yaml
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

import bearing_formation
from bearing_formation.diagrams import monitor
from bearing_formation.diagrams.build import build
from bearing_formation.diagrams.cli import main
from bearing_formation.diagrams.scenario import FaultSpec
from bearing_formation.diagrams.scenario_io import (
    dump_scenario,
    equal_scenarios,
    scenario_from_dict,
    scenario_to_dict,
)
from bearing_formation.systems.faults import (
    BearingFaults,
    MessageLink,
    RotorEfficiency,
    WheelLimit,
)
from bearing_formation.systems.mpc.quadrotor_follower import (
    QuadrotorFollowerModel,
)
from bearing_formation.systems.tracking import (
    QuadrotorAttitudeThrustController,
)


def _with_faults(name, *faults, duration=None):
    scenario = bearing_formation.load_scenario(name)
    changes = {"faults": tuple(FaultSpec(**f) for f in faults)}
    if duration is not None:
        changes["duration"] = duration
    return scenario.replace(**changes)


# ---- scenario data ---------------------------------------------------
def test_faults_round_trip_through_the_export():
    scenario = _with_faults(
        "team",
        dict(type="bearing_dropout", agent="ugv_1", start=25, duration=1),
        dict(type="bearing_outliers", agent="ugv_2", probability=0.01,
             magnitude=0.5),
        dict(type="message_loss", agent="ugv_2", probability=0.1,
             bursts=[{"start": 30, "duration": 0.5}]),
        dict(type="message_delay", agent="ugv_1", seconds=0.02),
        dict(type="solver_failure", agent="uav_follower", probability=0.05),
        dict(type="rotor_efficiency", agent="uav_follower", rotor=0,
             factor=0.8, start=25),
        dict(type="wheel_limit", agent="ugv_1", limit=10, start=20))
    text = dump_scenario(scenario)
    again = scenario_from_dict(yaml.safe_load(text))
    assert equal_scenarios(scenario, again)
    assert dump_scenario(again) == text
    assert scenario_to_dict(scenario)["faults"][3] == {
        "type": "message_delay", "agent": "ugv_1", "seconds": 0.02}
    # No faults: the export has no `faults:` key (files stay as they were).
    assert "faults" not in scenario_to_dict(
        bearing_formation.load_scenario("team"))


@pytest.mark.parametrize("fault, message", [
    ({"type": "bearing_dropout", "agent": "ugv_1", "start": 1},
     "faults[0].duration: missing"),
    ({"type": "bearing_dropout", "agent": "ugv_1", "start": 1,
      "duration": 0}, "faults[0].duration: must be positive"),
    ({"type": "gremlins", "agent": "ugv_1"}, "faults[0].type: must be one of"),
    ({"agent": "ugv_1"}, "faults[0].type: missing"),
    ({"type": "solver_failure", "agent": "ugv_9", "probability": 0.1},
     "faults[0].agent: unknown agent 'ugv_9'"),
    ({"type": "solver_failure", "agent": "uav_leader", "probability": 0.1},
     "faults[0].agent: a solver_failure acts on an MPC follower"),
    ({"type": "solver_failure", "agent": "ugv_1", "probability": 1.5},
     "faults[0].probability: must be in [0, 1]"),
    ({"type": "solver_failure", "agent": "ugv_1", "probability": ".nan"},
     "faults[0].probability: must be a number"),
    ({"type": "rotor_efficiency", "agent": "ugv_1", "rotor": 0,
      "factor": 0.8, "start": 1}, "faults[0].agent: a rotor_efficiency "
     "needs a quadrotor"),
    ({"type": "rotor_efficiency", "agent": "uav_follower", "rotor": 4,
      "factor": 0.8, "start": 1}, "faults[0].rotor: must be 0, 1, 2 or 3"),
    ({"type": "wheel_limit", "agent": "ugv_1", "limit": -1, "start": 1},
     "faults[0].limit: must be positive"),
    ({"type": "message_loss", "agent": "ugv_1",
      "bursts": [{"start": 1}]}, "faults[0].bursts[0]: must be"),
    ({"type": "message_delay", "agent": "ugv_1", "seconds": 0.1,
      "probability": 0.2}, "faults[0].probability: a message_delay has no "
     "probability"),
    ({"type": "message_delay", "agent": "ugv_1", "seconds": 0.1,
      "colour": 2}, "faults[0].colour: unknown key"),
])
def test_a_bad_fault_is_one_line_naming_its_key_and_exit_2(
        tmp_path, capsys, fault, message):
    data = scenario_to_dict(bearing_formation.load_scenario("team"))
    data["faults"] = [fault]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError) as error:
        bearing_formation.load_scenario(str(path))
    assert str(error.value).startswith(message), str(error.value)
    assert main(["run", str(path), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


# ---- the injectors ---------------------------------------------------
def _one_system(system, inputs, seed=0):
    """A diagram with `system` fed by constants (port name -> value)."""
    builder = DiagramBuilder()
    builder.AddNamedSystem("system", system)
    for name, value in inputs.items():
        source = builder.AddSystem(ConstantVectorSource(np.asarray(value)))
        builder.Connect(source.get_output_port(),
                        system.GetInputPort(name))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    diagram.SetRandomContext(simulator.get_mutable_context(),
                             RandomGenerator(seed))
    simulator.Initialize()
    return simulator, system.GetMyContextFromRoot(simulator.get_context())


def test_bearing_dropout_delivers_no_measurement_and_says_so():
    g = np.array([0.6, 0.6, 0.52915])
    faults = BearingFaults(0.001, dropouts=[(0.1, 0.2)])
    simulator, context = _one_system(faults, {"bearing": g})
    simulator.AdvanceTo(0.05)
    np.testing.assert_allclose(faults.GetOutputPort("bearing").Eval(context),
                               g, atol=0)
    assert faults.GetOutputPort("bearing_valid").Eval(context)[0] == 1.0
    simulator.AdvanceTo(0.15)
    np.testing.assert_array_equal(
        faults.GetOutputPort("bearing").Eval(context), np.zeros(3))
    assert faults.GetOutputPort("bearing_valid").Eval(context)[0] == 0.0
    simulator.AdvanceTo(0.3)
    assert faults.GetOutputPort("bearing_valid").Eval(context)[0] == 1.0
    # 100 steps without a measurement (t = 0.100 ... 0.199).
    assert faults.GetOutputPort("counts").Eval(context)[1] == 100


def test_message_link_delays_holds_and_knows_the_age():
    link = MessageLink(2, 0.001, bursts=[(0.1, 0.15)], delay=0.01)
    builder = DiagramBuilder()
    builder.AddNamedSystem("link", link)
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial
    time = PiecewisePolynomial.FirstOrderHold(
        [0.0, 1.0], np.array([[0.0, 1.0], [0.0, 2.0]]))
    source = builder.AddSystem(TrajectorySource(time))
    builder.Connect(source.get_output_port(), link.GetInputPort("message"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.Initialize()
    context = link.GetMyContextFromRoot(simulator.get_context())
    simulator.AdvanceTo(0.05)
    message = link.GetOutputPort("message").Eval(context)
    age = link.GetOutputPort("message_age").Eval(context)[0]
    # Sent at the last update before 0.05 minus the 10-ms delay.
    np.testing.assert_allclose(message, [0.05 - age, 2 * (0.05 - age)],
                               atol=1e-12)
    assert 0.01 <= age <= 0.0111
    simulator.AdvanceTo(0.14)
    age = link.GetOutputPort("message_age").Eval(context)[0]
    assert age > 0.04  # held through the burst
    simulator.AdvanceTo(0.2)
    lost, oldest = link.GetOutputPort("counts").Eval(context)
    # Last delivered at 0.099 (sent 0.089), the next at 0.150.
    assert lost == 50 and oldest == pytest.approx(0.06, abs=1e-9)
    assert link.GetOutputPort("message_age").Eval(context)[0] < 0.0111


def test_rotor_efficiency_and_wheel_limit_change_at_their_start():
    worn = RotorEfficiency([(0, 0.8, 0.1)])
    simulator, context = _one_system(worn, {"rotor_speeds_squared":
                                            np.full(4, 100.0)})
    np.testing.assert_allclose(worn.get_output_port().Eval(context),
                               [100.0] * 4)
    simulator.AdvanceTo(0.1)
    np.testing.assert_allclose(worn.get_output_port().Eval(context),
                               [80.0, 100.0, 100.0, 100.0])
    wheels = WheelLimit(5.0, 0.1)
    simulator, context = _one_system(wheels, {"wheel_speeds": [7.0, -9.0]})
    np.testing.assert_allclose(wheels.get_output_port().Eval(context),
                               [7.0, -9.0])
    simulator.AdvanceTo(0.2)
    np.testing.assert_allclose(wheels.get_output_port().Eval(context),
                               [5.0, -5.0])
    with pytest.raises(ValueError, match="factor"):
        RotorEfficiency([(0, 1.5, 0.0)])


# ---- the followers ---------------------------------------------------
def test_a_follower_predicts_through_a_dropout_with_its_own_model():
    clean = bearing_formation.load_scenario("uav-ugv").replace(duration=0.6)
    faulty = _with_faults(
        "uav-ugv", dict(type="bearing_dropout", agent="ugv_1", start=0.2,
                        duration=0.3), duration=0.6)
    runs = [build(s).simulate(0.6, seed=0) for s in (clean, faulty)]
    handling = runs[1].mpc_stats["ugv_1"]["fault_handling"]
    assert handling["predicted_steps"] == 300
    assert runs[1].fault_counts["ugv_1"]["bearing"][1] == 300
    a, b = (r.agents["ugv_1"] for r in runs)
    assert np.all(np.isfinite(b.pose)) and np.all(np.isfinite(b.command))
    # Dead reckoning on the model and the last message: the follower
    # drives on much as with its sensor (0.3 s without a measurement).
    assert np.max(np.abs(a.pose[:2] - b.pose[:2])) < 0.01
    summary = runs[1].summary()
    assert summary["faults"][0]["counts"] == {
        "steps_without_measurement": 300, "steps_predicted": 300}
    edge = summary["edges"][0]
    assert edge["recovery_time_s"][0]["window_s"] == [0.2, 0.5]


def test_outliers_are_rejected_by_the_gate_and_the_seed_repeats_the_run():
    scenario = _with_faults(
        "uav-ugv",
        dict(type="bearing_outliers", agent="ugv_1", probability=0.05,
             magnitude=1.0),
        dict(type="message_loss", agent="ugv_1", probability=0.2),
        duration=0.4)
    built = build(scenario)
    first, again = (built.simulate(0.4, seed=7) for _ in range(2))
    other = built.simulate(0.4, seed=8)
    handling = first.mpc_stats["ugv_1"]["fault_handling"]
    injected = int(first.fault_counts["ugv_1"]["bearing"][0])
    assert 5 < injected < 40
    # All but an outlier along g (a small chord) or one injected at the
    # last step (read in the next).
    assert injected - 2 <= handling["rejected_bearings"] <= injected
    lost = first.fault_counts["ugv_1"]["message"][0]
    assert 40 < lost < 120
    np.testing.assert_array_equal(first.agents["ugv_1"].pose,
                                  again.agents["ugv_1"].pose)
    assert first.mpc_stats["ugv_1"]["fault_handling"] == \
        again.mpc_stats["ugv_1"]["fault_handling"]
    assert other.fault_counts["ugv_1"]["bearing"][0] != injected or \
        other.fault_counts["ugv_1"]["message"][0] != lost
    # Without the gate the outliers reach the MPC and move the follower.
    clean = build(bearing_formation.load_scenario("uav-ugv")).simulate(
        0.4, seed=7)
    assert np.max(np.abs(clean.agents["ugv_1"].pose[:2]
                         - first.agents["ugv_1"].pose[:2])) < 0.005


def test_forced_solver_failures_are_counted_and_bounded():
    scenario = _with_faults(
        "uav-uav", dict(type="solver_failure", agent="uav_follower",
                        probability=0.5), duration=0.3)
    run = build(scenario).simulate(0.3, seed=3)
    stats = run.mpc_stats["uav_follower"]
    handling = stats["fault_handling"]
    assert 100 < handling["forced_failures"] < 200
    assert stats["failures"] == handling["forced_failures"]
    # Runs of five failures restart cold: at p = 0.5 that happens.
    assert handling["max_consecutive_failures"] >= 5
    assert handling["cold_restarts"] >= 1
    log = run.agents["uav_follower"]
    assert np.all(np.isfinite(log.pose)) and np.all(np.isfinite(log.command))
    entry = run.summary()["faults"][0]
    assert entry["counts"]["forced"] == handling["forced_failures"]


# ---- attitude guards -------------------------------------------------
def test_the_plan_has_a_soft_tilt_limit():
    model = QuadrotorFollowerModel(max_tilt=0.6)
    x = np.zeros((3, 12))
    x[1, 9], x[2, 10] = 0.7, -0.9
    reference = {"bearing": np.zeros((1, 3)),
                 "velocity_reference": np.zeros((1, 3)),
                 "leader_rates": np.zeros((1, 3)),
                 "leader_rpy": np.zeros((1, 3)),
                 "leader_actuation": np.zeros((1, 4))}
    r, Jx, _ = model.stage_residuals(x, np.zeros((3, 4)), reference)
    np.testing.assert_allclose(r[:, 16:], [[0, 0], [-0.1, 0], [0, 0.3]],
                               atol=1e-12)
    eps = 1e-7
    for k in range(3):
        for j in (9, 10):
            dx = x.copy()
            dx[k, j] += eps
            r2 = model.stage_residuals(dx, np.zeros((3, 4)), reference)[0]
            np.testing.assert_allclose((r2[k, 16:] - r[k, 16:]) / eps,
                                       Jx[k, 16:, j], atol=1e-5)
    with pytest.raises(ValueError, match="max_tilt"):
        QuadrotorFollowerModel(max_tilt=2.0)


def test_the_tracker_saturates_its_tilt_compensation():
    controller = QuadrotorAttitudeThrustController()
    context = controller.CreateDefaultContext()
    x = np.zeros(12)
    x[4] = np.pi / 2 - 1e-9  # at the singularity
    controller.GetInputPort("state").FixValue(context, x)
    controller.GetInputPort("acceleration_command").FixValue(
        context, [0, 0, 0])
    controller.GetInputPort("feedforward_acceleration").FixValue(
        context, [0, 0, 0])
    wrench = controller.get_output_port().Eval(context)
    assert np.all(np.isfinite(wrench))
    np.testing.assert_allclose(wrench[3], 1.5 * 9.81 / np.cos(0.6),
                               rtol=1e-12)


def test_a_run_at_the_euler_singularity_stops_naming_agent_and_time(
        monkeypatch, tmp_path, capsys):
    built = build(bearing_formation.load_scenario("uav-tracking"))
    simulator = Simulator(built.diagram)
    simulator.set_monitor(monitor.attitude_monitor(built))
    context = simulator.get_mutable_context()
    plant = built.agents["uav"].plant
    x = np.zeros(12)
    x[2], x[4], x[10] = 1.0, 1.3, 20.0  # pitching up fast
    plant.GetMyMutableContextFromRoot(context).SetContinuousState(x)
    simulator.Initialize()
    with pytest.raises(monitor.EulerSingularityError,
                       match=r"euler singularity: uav reached pitch 1\.4"):
        monitor.advance(simulator, 1.0)
    assert context.get_time() < 0.02
    assert np.all(np.isfinite(plant.GetMyContextFromRoot(context)
                              .get_continuous_state_vector().CopyToVector()))
    # The command line: one line, exit code 3.
    monkeypatch.setattr(monitor, "PITCH_LIMIT", 1e-4)
    assert main(["run", "uav-tracking", "--duration", "1", "--out",
                 str(tmp_path), "--quiet", "--no-plots"]) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("formation: stopped: euler singularity: uav "
                          "reached pitch") and " at t = " in err


def test_max_tilt_is_a_quadrotor_setting():
    scenario = bearing_formation.load_scenario("uav-ugv")
    data = scenario_to_dict(scenario)
    data["agents"][1]["controller"]["max_tilt"] = 0.4
    with pytest.raises(ValueError, match=r"agents\[1\]\.controller\.max_tilt:"
                       " only a quadrotor"):
        scenario_from_dict(data)
    data = scenario_to_dict(bearing_formation.load_scenario("uav-uav"))
    data["agents"][1]["controller"]["max_tilt"] = 0.4
    loaded = scenario_from_dict(data)
    assert loaded.agents[1].controller.max_tilt == 0.4
    assert build(loaded).mpcs["uav_follower"].model.max_tilt == 0.4
    data["agents"][1]["controller"]["max_tilt"] = 1.6
    with pytest.raises(ValueError, match=r"max_tilt: must be in"):
        scenario_from_dict(data)


def test_the_disturbance_observer_estimates_what_a_worn_rotor_lacks():
    # On by default (the scenario sets nothing), off when set false.
    data = scenario_to_dict(bearing_formation.load_scenario("uav-uav"))
    assert "disturbance_observer" not in data["agents"][1]["controller"]
    data["agents"][1]["controller"]["disturbance_observer"] = False
    assert not build(scenario_from_dict(data)).mpcs[
        "uav_follower"].disturbance_observer
    del data["agents"][1]["controller"]["disturbance_observer"]
    data["faults"] = [{"type": "rotor_efficiency", "agent": "uav_follower",
                       "rotor": 0, "factor": 0.8, "start": 0.3}]
    built = build(scenario_from_dict(data))
    assert built.mpcs["uav_follower"].disturbance_observer
    simulator = Simulator(built.diagram)
    simulator.Initialize()
    simulator.AdvanceTo(1.3)
    context = simulator.get_context()
    mpc = built.mpcs["uav_follower"]
    estimate = mpc.GetMyContextFromRoot(context).get_discrete_state(
        mpc._disturbance_index).get_value()
    agent = built.agents["uav_follower"]
    u2 = agent.system.GetOutputPort("rotor_speeds_squared").Eval(
        agent.system.GetMyContextFromRoot(context))
    # What rotor 0 at 80 % lacks: 0.2 of its column of [tau, T] = F u^2.
    wrench = np.linalg.inv(agent.plant.params.wrench_mapper_matrix())
    lacking = 0.2 * wrench[:, 0] * u2[0]
    np.testing.assert_allclose(estimate, lacking, rtol=0.25,
                               atol=0.02 * abs(lacking[3]))
    with pytest.raises(ValueError, match="disturbance_observer: only a "
                       "quadrotor"):
        data = scenario_to_dict(bearing_formation.load_scenario("uav-ugv"))
        data["agents"][1]["controller"]["disturbance_observer"] = True
        scenario_from_dict(data)


def test_the_disturbance_estimate_is_bounded_when_a_rotor_nearly_dies():
    # A rotor at 5 %: the rotors saturate and more is "lacking" than they
    # can give; the estimate stops at half their authority per component.
    data = scenario_to_dict(bearing_formation.load_scenario("uav-uav"))
    data["faults"] = [{"type": "rotor_efficiency", "agent": "uav_follower",
                       "rotor": 0, "factor": 0.05, "start": 0.1}]
    built = build(scenario_from_dict(data))
    simulator = Simulator(built.diagram)
    simulator.Initialize()
    mpc = built.mpcs["uav_follower"]
    largest = np.zeros(4)
    for t in np.arange(0.1, 0.8, 0.05):
        simulator.AdvanceTo(t)
        estimate = mpc.GetMyContextFromRoot(
            simulator.get_context()).get_discrete_state(
            mpc._disturbance_index).get_value()
        assert np.all(np.isfinite(estimate))
        largest = np.maximum(largest, np.abs(estimate))
    limit = mpc._disturbance_limit
    assert np.all(largest <= limit + 1e-12)
    assert np.any(largest >= limit - 1e-12)  # it did wind up to the bound


def test_recovery_time_is_from_a_windows_end_until_the_error_stays_low():
    from bearing_formation.diagrams.metrics import recovery_time
    t = np.arange(0.0, 10.0, 0.01)
    error = np.where((t > 5.0) & (t < 6.5), 0.1, 0.01)
    assert recovery_time(t, error, 6.0) == pytest.approx(0.5)
    # A later excursion counts, up to the next fault window only.
    assert recovery_time(t, error, 2.0) == pytest.approx(4.5)
    assert recovery_time(t, error, 2.0, until=5.0) == 0.0
    assert recovery_time(t, np.where(t > 3.0, 0.2, 0.0), 2.0) is None
