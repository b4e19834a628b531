import numpy as np
import pytest

from bearing_formation.systems.reference import ReferenceSource, UnicycleReference


def test_reference_matches_the_thesis_profile_and_is_continuous():
    ref = UnicycleReference()
    assert ref.speed_commands(5.0).tolist() == [0.05, 0.0]
    assert ref.speed_commands(15.0).tolist() == [0.05, 0.02]
    assert ref.speed_commands(35.0).tolist() == [0.05, -0.02]
    np.testing.assert_allclose(ref.pose(10.0), [0.5, 0.0, 0.0], atol=1e-15)
    # Heading integrates the turn rates: +0.2 rad then back to 0.
    assert ref.pose(20.0)[2] == pytest.approx(0.2)
    assert ref.pose(50.0)[2] == pytest.approx(0.0, abs=1e-15)
    for t in (10.0, 20.0, 30.0, 40.0):
        np.testing.assert_allclose(ref.pose(t - 1e-9), ref.pose(t + 1e-9),
                                   atol=1e-9)


def test_velocity_and_acceleration_are_the_derivatives_of_position():
    ref = UnicycleReference(altitude=2.0)
    h = 1e-5
    for t in (3.0, 14.0, 25.0, 33.3, 47.0):
        p_minus, p_plus = ref.evaluate(t - h)[0], ref.evaluate(t + h)[0]
        position, velocity, acceleration, *_ = ref.evaluate(t)
        assert position[2] == 2.0
        np.testing.assert_allclose((p_plus - p_minus) / (2 * h), velocity,
                                   atol=1e-9)
        v_minus, v_plus = ref.evaluate(t - h)[1], ref.evaluate(t + h)[1]
        np.testing.assert_allclose((v_plus - v_minus) / (2 * h), acceleration,
                                   atol=1e-9)


def test_arc_is_exact():
    # A full circle of radius v / w returns to the start.
    ref = UnicycleReference(speed=0.1, turn_rates=((0.0, 0.5),))
    np.testing.assert_allclose(ref.pose(2 * np.pi / 0.5)[:2], [0.0, 0.0],
                               atol=1e-12)
    np.testing.assert_allclose(ref.pose(np.pi / 0.5)[:2], [0.0, 0.4],
                               atol=1e-12)


def test_reference_source_ports():
    source = ReferenceSource(UnicycleReference(altitude=2.0))
    context = source.CreateDefaultContext()
    context.SetTime(15.0)
    expected = UnicycleReference(altitude=2.0).evaluate(15.0)
    np.testing.assert_allclose(source.GetOutputPort("position").Eval(context),
                               expected[0])
    np.testing.assert_allclose(source.GetOutputPort("pose").Eval(context),
                               np.append(expected[0], expected[3]))
    np.testing.assert_allclose(
        source.GetOutputPort("speed_commands").Eval(context), [0.05, 0.02])


@pytest.mark.parametrize("kwargs, field", [
    ({"turn_rates": ((1.0, 0.0),)}, "turn_rates"),
    ({"turn_rates": ((0.0, 0.0), (0.0, 1.0))}, "turn_rates"),
    ({"speed": float("nan")}, "speed"),
    ({"start": (0.0, 0.0)}, "start")])
def test_bad_reference_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        UnicycleReference(**kwargs)
