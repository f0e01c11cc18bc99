"""Tests of the MPL session simulator."""

import numpy as np
import pytest

from engine.mpl import (
    DRIFT_SENSOR,
    MPL_SENSORS,
    SENSOR_GROUPS,
    SENSOR_NAMES,
    STEP_SECONDS,
    MPLSession,
)


@pytest.fixture(scope="module")
def session():
    return MPLSession(seed=0)


@pytest.fixture(scope="module")
def stream(session):
    return session.generate()


def columns(stream, group):
    return stream.values[:, list(SENSOR_GROUPS[group])]


def test_default_session_has_6792_steps_of_108_sensors(stream):
    assert stream.values.shape == (6792, 108)
    assert len(SENSOR_NAMES) == len(set(SENSOR_NAMES)) == 108
    assert np.allclose(np.diff(stream.times), STEP_SECONDS)


def test_periods_alternate_rest_and_movement_of_five_minutes(stream):
    names = [p.name for p in stream.periods]
    assert names == ["rest 1", "movement 1", "rest 2", "movement 2", "rest 3", "movement 3"]
    assert stream.periods[0].start == 0 and stream.periods[-1].stop == 6792
    for before, after in zip(stream.periods, stream.periods[1:]):
        assert before.stop == after.start
    for period in stream.periods:
        assert abs(len(period) * STEP_SECONDS - 300.0) < 2 * STEP_SECONDS


def test_sensor_list_units_and_ranges():
    units = {spec.unit for spec in MPL_SENSORS}
    assert units == {"rad", "rad/s", "N·m", "°C", "m/s²", "kPa"}
    assert all(spec.low < spec.high for spec in MPL_SENSORS)
    assert len(SENSOR_GROUPS["accelerometers"]) == 15
    assert len(SENSOR_GROUPS["pressure"]) == 25
    for quantity in ("position", "velocity", "load", "temperature"):
        assert len(SENSOR_GROUPS[quantity]) == 17


def test_elbow_group_holds_the_four_elbow_sensors():
    names = [SENSOR_NAMES[i] for i in SENSOR_GROUPS["elbow"]]
    assert names == ["elbow_position", "elbow_velocity", "elbow_load", "elbow_temperature"]


def test_readings_lie_in_declared_ranges(stream):
    low = np.array([s.low for s in MPL_SENSORS])
    high = np.array([s.high for s in MPL_SENSORS])
    assert np.all(stream.values >= low) and np.all(stream.values <= high)


def test_velocity_is_the_derivative_of_position(stream, session):
    position, velocity = columns(stream, "position"), columns(stream, "velocity")
    derivative = np.gradient(position, STEP_SECONDS, axis=0)
    mismatch = np.sqrt(np.mean((derivative - velocity) ** 2, axis=0))
    noise = session.noise_std[list(SENSOR_GROUPS["velocity"])]
    moving = stream.period("movement 1").slice
    assert np.all(mismatch < 2.0 * noise)  # agreement up to sensor noise
    assert np.all(np.sqrt(np.mean(velocity[moving] ** 2, axis=0)) > 4.0 * noise)  # and it does move


@pytest.mark.parametrize("rest", ["rest 1", "rest 2", "rest 3"])
def test_rest_is_constant_up_to_the_noise(stream, session, rest):
    block = stream.values[stream.period(rest).slice]
    indices = [i for q in ("position", "velocity", "load") for i in SENSOR_GROUPS[q]]
    indices = [i for i in indices if SENSOR_NAMES[i] != DRIFT_SENSOR]
    spread = block[:, indices].std(axis=0)
    assert np.all(spread < 1.3 * session.noise_std[indices])


def test_temperatures_rise_over_the_session_and_faster_while_moving(stream):
    temperature = columns(stream, "temperature")
    assert np.all(temperature[-50:].mean(axis=0) > temperature[:50].mean(axis=0) + 1.0)
    slopes = {
        p.name: np.polyfit(stream.times[p.slice], temperature[p.slice], 1)[0] for p in stream.periods
    }
    for k in (1, 2, 3):
        assert np.all(slopes[f"movement {k}"] > slopes[f"rest {k}"])
        assert np.all(slopes[f"rest {k}"] > 0)


def test_load_sensor_drifts_in_rest_3(stream, session):
    column = stream.values[:, SENSOR_NAMES.index(DRIFT_SENSOR)]
    noise = session.noise_std[SENSOR_NAMES.index(DRIFT_SENSOR)]
    rest2, rest3 = stream.period("rest 2").slice, stream.period("rest 3").slice
    slope2 = np.polyfit(stream.times[rest2], column[rest2], 1)[0]
    slope3 = np.polyfit(stream.times[rest3], column[rest3], 1)[0]
    assert abs(slope2) * 300 < noise
    assert slope3 * 300 > 20 * noise  # a clear, slow ramp over the 300 s
    assert column[rest3][-100:].mean() - column[rest3][:100].mean() > 10 * noise


def test_pressure_only_in_contact(stream, session):
    pressure = columns(stream, "pressure")
    for rest in ("rest 1", "rest 2", "rest 3"):
        assert pressure[stream.period(rest).slice].max() < 5 * session.noise_std[-1]
    moving = pressure[stream.period("movement 1").slice]
    assert moving.max() > 50.0
    in_contact = moving.max(axis=1) > 1.0
    assert 0.05 < in_contact.mean() < 0.5  # the grasp is part of the pattern only


def test_load_depends_on_pose_through_gravity(stream):
    elbow_load = stream.values[:, SENSOR_NAMES.index("elbow_load")]
    moving = stream.period("movement 1").slice
    assert elbow_load[moving].std() > 5 * elbow_load[stream.period("rest 1").slice].std()


def test_same_seed_same_stream_other_seed_other_stream():
    a = MPLSession(duration_s=120.0, seed=5).generate()
    b = MPLSession(duration_s=120.0, seed=5).generate()
    c = MPLSession(duration_s=120.0, seed=6).generate()
    assert np.array_equal(a.values, b.values)
    assert not np.allclose(a.values, c.values)


def test_repeats_vary_but_keep_their_structure(stream):
    position = columns(stream, "position")
    start = stream.period("movement 1").start
    length = int(100 / STEP_SECONDS)
    first, second = position[start : start + length], position[start + length : start + 2 * length]
    assert np.abs(first - second).max() > 0.02  # not a perfect loop
    assert np.corrcoef(first.ravel(), second.ravel())[0, 1] > 0.9  # but the same pattern


def test_longer_sessions_continue_the_cycle_and_extend_the_shorter_one(stream):
    longer = MPLSession(duration_s=2 * 3600.0, seed=0).generate()
    assert [p.name for p in longer.periods][-2:] == ["rest 12", "movement 12"]
    assert np.array_equal(longer.values[: stream.n_steps], stream.values)
