"""Tests of CSV input/output and the min-max normaliser."""

import json

import numpy as np
import pytest

from engine.datasets import BELOW_ONE, CsvFormatError, MinMaxNormaliser, SensorStream, read_csv, write_csv
from engine.mpl import MPL_SENSORS, MPLSession


@pytest.fixture(scope="module")
def stream():
    return MPLSession(duration_s=60.0, seed=4).generate()


def test_csv_round_trip_is_bit_exact(tmp_path, stream):
    path = tmp_path / "s.csv"
    write_csv(path, stream)
    back = read_csv(path)
    assert back.sensor_names == stream.sensor_names
    assert np.array_equal(back.values, stream.values)
    assert np.array_equal(back.times, stream.times)


def test_csv_without_time_column_uses_the_step(tmp_path):
    path = tmp_path / "s.csv"
    values = np.random.default_rng(0).normal(size=(5, 3)) / 7
    write_csv(path, values, sensor_names=["a", "b", "c"])
    back = read_csv(path, step_s=0.5)
    assert np.array_equal(back.values, values)
    assert back.times.tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]


def test_csv_without_time_column_or_step_is_an_error(tmp_path):
    path = tmp_path / "s.csv"
    write_csv(path, np.ones((3, 2)), sensor_names=["a", "b"])
    with pytest.raises(CsvFormatError, match="no time column 't' found.*pass --time-column NAME or --step SECONDS"):
        read_csv(path)


def test_missing_values_are_nan_and_counted(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("t,a,b\n0,1,nan\n1,,NaN\n2,null,3\n3,NA,4\n")
    back = read_csv(path)
    assert np.isnan(back.values).tolist() == [[False, True], [True, True], [True, False], [True, False]]
    assert back.missing_counts().tolist() == [3, 2] and back.missing_by_sensor() == {"a": 3, "b": 2}


def test_custom_time_column(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("a,time\n1,10\n2,11\n")
    back = read_csv(path, time_column="time")
    assert back.sensor_names == ("a",) and back.times.tolist() == [10.0, 11.0]


@pytest.mark.parametrize(
    "text, line, column",
    [
        ("t,a,b\n0,1,2\n1,x,3\n", "line 3", "column 'a' (index 1)"),
        ("t,a,b\n0,1,2\n1,2,3\n2,4\n", "line 4", "column 'b' (index 2)"),
        ("t,a,b\n0,1,2,9\n", "line 2", "(index 3)"),
        ("t,a,a\n0,1,2\n", "line 1", "column 'a' (index 2)"),
        ("t,a,b\n0,1,2\n1,2,-inf\n", "line 3", "column 'b' (index 2)"),
        ("t,a,b\n0,1,2\n0,2,3\n", "line 3", "time column 't' (index 0)"),
        ("t,a,b\n0,1,2\n,2,3\n", "line 3", "time column 't' (index 0)"),
        ("t,a,b\n0,inf,2\n", "line 2", "column 'a' (index 1)"),
        ("", "line 1", "empty file"),
    ],
)
def test_bad_files_name_line_and_column(tmp_path, text, line, column):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(CsvFormatError) as error:
        read_csv(path)
    assert line in str(error.value) and column in str(error.value)
    assert isinstance(error.value, ValueError)


def test_normaliser_from_ranges_maps_into_unit_interval():
    norm = MinMaxNormaliser.from_ranges([0.0, -2.0], [4.0, 2.0])
    out = norm.transform(np.array([[0.0, -2.0], [1.0, 0.0], [4.0, 2.0], [9.0, -5.0]]))
    assert out.tolist() == [[0.0, 0.0], [0.25, 0.5], [BELOW_ONE, BELOW_ONE], [BELOW_ONE, 0.0]]
    assert np.all(out < 1.0)
    assert norm.clipped_counts.tolist() == [2, 2]  # the value at `high` counts as clipped


def test_normaliser_from_mpl_specs_keeps_simulated_data_in_range(stream):
    norm = MinMaxNormaliser.from_specs(MPL_SENSORS)
    out = norm.transform(stream.values)
    assert out.shape == stream.values.shape and out.min() >= 0 and out.max() < 1
    assert norm.clipped_counts.sum() == 0


def test_normaliser_from_calibration_handles_constant_columns():
    window = np.array([[1.0, 5.0], [3.0, 5.0]])
    norm = MinMaxNormaliser.from_calibration(window)
    assert norm.transform([2.0, 5.0]).tolist() == [0.5, 0.0]
    assert norm.transform([2.0, 6.0]).tolist() == [0.5, BELOW_ONE]
    assert np.all(np.isfinite(norm.transform(window)))


def test_nan_names_the_sensor():
    norm = MinMaxNormaliser.from_ranges([0, 0], [1, 1], sensor_names=["a", "b"])
    with pytest.raises(ValueError, match="'b'"):
        norm.transform([0.5, np.nan])


def test_normaliser_state_round_trip_through_json():
    norm = MinMaxNormaliser.from_ranges([0.0, 1.0], [2.0, 3.0], sensor_names=["a", "b"])
    norm.transform([5.0, 2.0])
    again = MinMaxNormaliser.from_state_dict(json.loads(json.dumps(norm.state_dict())))
    assert again.clipped_counts.tolist() == [1, 0]
    assert np.array_equal(again.transform([1.0, 2.5]), norm.transform([1.0, 2.5]))


def test_stream_checks_shapes():
    with pytest.raises(ValueError):
        SensorStream(np.zeros((3, 2)), np.zeros(4), ("a", "b"))
    with pytest.raises(ValueError):
        SensorStream(np.zeros((3, 2)), np.zeros(3), ("a",))
