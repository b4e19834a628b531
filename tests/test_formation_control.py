import dataclasses

import numpy as np
import pytest

from bearing_formation.diagrams.build import build as build_formation
from bearing_formation.diagrams.formation import summarize_formation
from bearing_formation.diagrams.formation.library import (
    bearing_leaderless,
    bearing_quadrotors,
    bearing_tracking,
)
from bearing_formation.systems.formation_control import (
    BearingFormationController,
    YawKinematicsPlant,
)


def test_leaderless_law_converges_and_keeps_centroid_and_scale():
    scenario = bearing_leaderless()
    run = build_formation(scenario).simulate()
    summary = summarize_formation(run)
    assert max(e["bearing_error"]["final"] for e in summary["edges"]) < 1e-3
    formation = summary["formation"]
    assert formation["centroid_drift_m"] < 1e-9
    assert formation["scale_final_m"] == pytest.approx(
        formation["scale_initial_m"], rel=1e-6)


def test_proportional_law_with_stationary_leaders_reaches_the_target():
    scenario = dataclasses.replace(bearing_tracking(), law="proportional",
                                   leader_velocity=(), gain=3.0,
                                   duration=40.0)
    run = build_formation(scenario).simulate()
    target = scenario.target_at(run.times[-1])
    np.testing.assert_allclose(run.positions[:, :, -1], target, atol=1e-3)
    # The leaders did not move.
    np.testing.assert_allclose(run.positions[0] - run.positions[0][:, :1], 0.0)


def test_pi_law_tracks_leaders_at_constant_velocity():
    scenario = bearing_tracking()
    run = build_formation(scenario).simulate()
    summary = summarize_formation(run)
    assert summary["formation"]["target_error_m"] < 5e-3
    # p_f*(t) moves with the leaders (Eq. 4.21-4.22).
    # (The leader's velocity steps at t = 10 s; the error-controlled
    # integrator crosses the step with an error of ~1e-4 m.)
    assert run.positions[0, 0, -1] == pytest.approx(3.0, abs=1e-3)


def test_quadrotor_formation_bearing_errors_converge():
    run = build_formation(bearing_quadrotors()).simulate()
    errors = run.bearing_errors()
    assert errors[:, 0].max() > 0.1
    assert errors[:, -1].max() < 1e-3


def test_controller_rejects_bad_configuration():
    with pytest.raises(ValueError, match="law"):
        BearingFormationController(2, 2, [[0, 1]], [[1, 0]], "nope")
    with pytest.raises(ValueError, match="leader"):
        BearingFormationController(2, 2, [[0, 1]], [[1, 0]], "proportional")
    with pytest.raises(ValueError, match="shape"):
        BearingFormationController(2, 2, [[0, 1]], [[1, 0, 0]],
                                   "leaderless")


def test_yaw_kinematics_plant_rotates_body_velocity():
    plant = YawKinematicsPlant()
    context = plant.CreateDefaultContext()
    context.SetContinuousState([0, 0, 0, np.pi / 2])
    plant.get_input_port().FixValue(context, [1.0, 0.0, 0.5, 0.2])
    np.testing.assert_allclose(
        plant.EvalTimeDerivatives(context).CopyToVector(),
        [0.0, 1.0, 0.5, 0.2], atol=1e-15)
    assert plant.ToAutoDiffXd() is not None
    assert plant.ToSymbolic() is not None
