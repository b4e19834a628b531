"""Summary figures of a bearing edge: chord, angle, settling time."""

import numpy as np
import pytest

from bearing_formation.diagrams.metrics import (
    bearing_error_figures, chord_to_degrees, degrees_to_chord,
    settling_time)


def test_chord_and_angle_are_inverse_and_match_the_geometry():
    a = np.array([1.0, 0.0, 0.0])
    for angle in (0.0, 1.0, 30.0, 90.0, 179.0):
        b = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle)),
                      0.0])
        chord = np.linalg.norm(a - b)
        np.testing.assert_allclose(chord_to_degrees(chord), angle, atol=1e-9)
        np.testing.assert_allclose(degrees_to_chord(angle), chord, atol=1e-12)
    np.testing.assert_allclose(chord_to_degrees(2.0), 180.0)


def test_settling_time_is_the_first_time_after_which_the_error_stays_low():
    times = np.arange(0.0, 10.0, 0.5)
    error = np.where(times < 3.0, 1.0, 0.01)
    error[10] = 0.06  # a late excursion at t = 5 s
    assert settling_time(times, error) == pytest.approx(5.5)
    assert settling_time(times, np.full(times.size, 0.01)) == 0.0
    never = np.full(times.size, 0.01)
    never[-1] = 0.2
    assert settling_time(times, never) is None


def test_bearing_error_figures_windows():
    times = np.linspace(0.0, 50.0, 5001)
    error = 0.5 * np.exp(-times / 2.0) + np.where(
        (times > 42.0) & (times < 43.0), 0.01, 0.0)
    chord, angle = bearing_error_figures(times, error)
    assert chord["max_last_10s"] == pytest.approx(0.01, abs=1e-6)
    # after 20 s the decay is below 3e-5: the bump dominates
    assert chord["max_after_20s"] == pytest.approx(0.01, abs=1e-7)
    assert chord["final"] == pytest.approx(0.5 * np.exp(-25.0))
    assert chord["settling_time_s"] == pytest.approx(
        2.0 * np.log(10.0), abs=0.011)
    np.testing.assert_allclose(angle["max_last_10s"],
                               np.degrees(2 * np.arcsin(0.005)), rtol=1e-6)
