"""Real recordings in: CSV dialects, missing values and time gaps (issue 12).

The UR3 CobotOps recording is read where the shared data lives (``../shared/data`` from the
repository root), never copied into the repository; CI has it, so a test that needs it
fails (does not skip) without it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.datasets import (CsvDialect, CsvFormatError, MissingValueHold, SensorStream, add_dialect_arguments,
                             dialect_from_args, fill_missing, find_gaps, read_csv, segment_slices, split_at_gaps,
                             write_csv)
from engine.mpl import MPLSession
from bench.shared_data import UR3_COBOTOPS, shared_data_candidates
from tests.conftest import REPO

UR3_PATH = UR3_COBOTOPS
UR3_LABELS = ("Num", "cycle", "Robot_ProtectiveStop", "grip_lost")
UR3_DIALECT = CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso", ignore=UR3_LABELS)
UR3_FLAGS = ["--separator", ";", "--decimal", ",", "--time-column", "Timestamp", "--time-format", "iso",
             "--ignore", "Num,cycle", "--ignore", "Robot_ProtectiveStop,grip_lost"]


@pytest.fixture(scope="module")
def ur3_path() -> Path:
    if not UR3_PATH.is_file():
        pytest.fail(f"the UR3 CobotOps recording is in none of {[str(p) for p in shared_data_candidates()]}")
    return UR3_PATH


@pytest.fixture(scope="module")
def ur3_fields(ur3_path) -> tuple[list[str], list[list[str]]]:
    """The file split by hand: its header names (stripped) and its rows' fields."""
    lines = ur3_path.read_text(encoding="utf-8").splitlines()
    header = [name.strip() for name in lines[0].split(";")]
    return header, [line.split(";") for line in lines[1:] if line.strip()]


@pytest.fixture(scope="module")
def ur3(ur3_path) -> SensorStream:
    return read_csv(ur3_path, UR3_DIALECT)


# ---------------------------------------------------------------------------- the UR3 file
def test_ur3_is_read_with_its_dialect(ur3, ur3_fields):
    header, rows = ur3_fields
    sensors = [name for name in header if name and name != "Timestamp" and name not in UR3_LABELS]
    assert ur3.values.shape == (len(rows), len(sensors)) == (len(rows), 19)
    assert ur3.sensor_names == tuple(sensors)
    assert ur3.sensor_names[0] == "Current_J0" and ur3.sensor_names[-1] == "Tool_current"
    # Decimal commas read as numbers: the first row's first current, as the file writes it.
    assert ur3.values[0, 0] == float(rows[0][header.index("Current_J0")].replace(",", "."))
    # ISO timestamps as seconds since the first row.
    assert ur3.times[0] == 0.0 and ur3.times[1] == pytest.approx(1.005, abs=1e-6)
    assert np.all(np.diff(ur3.times) > 0)
    assert ur3.sample_period_s == pytest.approx(1.005, abs=0.01)


def test_ur3_missing_values_are_counted_per_sensor(ur3, ur3_fields):
    header, rows = ur3_fields
    empty = {name: sum(1 for row in rows if row[header.index(name)].strip() == "") for name in ur3.sensor_names}
    assert ur3.missing_counts().tolist() == [empty[name] for name in ur3.sensor_names]
    assert sum(empty.values()) > 0 and ur3.missing_by_sensor() == {k: v for k, v in empty.items() if v}
    # Nothing is a silent zero: exactly the empty fields are NaN.
    assert int(np.isnan(ur3.values).sum()) == sum(empty.values())


def test_ur3_five_hour_gap_is_found_and_split(ur3):
    gaps = find_gaps(ur3.times)
    long = [gap for gap in gaps if gap.seconds > 3600]
    assert len(long) == 1 and 5 * 3600 < long[0].seconds < 5.5 * 3600
    segments = split_at_gaps(ur3)
    assert sum(segment.n_steps for segment in segments) == ur3.n_steps and len(segments) == len(gaps) + 1
    limit = 10 * ur3.sample_period_s
    assert all(np.diff(segment.times).max() <= limit for segment in segments)
    # The readings around the gap are in different segments; nothing was filled in between.
    before, after = long[0].index - 1, long[0].index
    starts = [part.start for part in segment_slices(ur3.times)]
    assert after in starts and before not in starts


def test_ur3_through_the_missing_value_hold(ur3):
    filled, hold = fill_missing(ur3)
    all_missing = int(np.isnan(ur3.values).all(axis=1).sum())
    assert all_missing > 0 and hold.skipped_readings == all_missing
    assert filled.n_steps == ur3.n_steps - all_missing and not np.isnan(filled.values).any()
    assert hold.missing_counts.tolist() == ur3.missing_counts().tolist()


# ---------------------------------------------------------------------------- wrong dialects
@pytest.mark.parametrize("dialect, expected", [
    (CsvDialect(), ["the header has one column 'Num;Timestamp;", "the separator looks like ';'",
                    "pass --separator ';'"]),
    (CsvDialect(separator=";"), ["no time column 't' found", "pass --time-column NAME or --step SECONDS"]),
    (CsvDialect(separator=";", time_column="Timestamp", time_format="iso", ignore=UR3_LABELS),
     ["line 2", "'0,109627604'", "pass --decimal ','"]),
    (CsvDialect(separator=";", decimal=",", time_column="Timestamp", ignore=UR3_LABELS),
     ["line 2", "time column 'Timestamp'", "'2022-10-26T08:17:21.847Z'", "pass --time-format iso"]),
    (CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="%Y-%m-%d %H:%M",
                ignore=UR3_LABELS), ["'2022-10-26T08:17:21.847Z' does not match --time-format '%Y-%m-%d %H:%M'"]),
    (CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso", ignore=("Num", "cycle")),
     ["line 2", "column 'Robot_ProtectiveStop' (index 22) 'False'", "pass --ignore Robot_ProtectiveStop,grip_lost"]),
    (CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso", ignore=("Num", "label")),
     ["--ignore names 'label', not in the header"]),
    (CsvDialect(separator=";", decimal=",", time_column="Timestamp", time_format="iso", ignore=UR3_LABELS, step_s=1.0),
     ["has its time column 'Timestamp' and a step", "drop --step"]),
])
def test_a_wrong_dialect_says_what_it_saw_and_what_to_pass(ur3_path, dialect, expected):
    with pytest.raises(CsvFormatError) as error:
        read_csv(ur3_path, dialect)
    for text in expected:
        assert text in str(error.value)


@pytest.mark.parametrize("text, dialect, expected", [
    ("a;b;c\n1;2;3\n", CsvDialect(step_s=1.0), ["one column 'a;b;c'", "pass --separator ';'"]),
    ("a\tb\n1\t2\n", CsvDialect(step_s=1.0), ["pass --separator '\\t'"]),
    ("t;a\n0;12,5\n", CsvDialect(separator=";"), ["line 2, not a number: column 'a' (index 1) '12,5'",
                                                 "pass --decimal ','"]),
    ("t;a\n0;1.500\n", CsvDialect(separator=";", decimal=","), ["'1.500'", "pass --decimal '.'"]),
    ("t,a,label\n0,1,open\n", CsvDialect(), ["column 'label' (index 2) 'open'", "pass --ignore label"]),
    ("t,a\n2022-01-01T00:00:00,1\n", CsvDialect(), ["not a number of seconds", "pass --time-format iso"]),
    ("t,a\nmonday,1\n", CsvDialect(time_format="iso"), ["'monday' is not an ISO 8601 timestamp"]),
    ("t,a,\n0,1,x\n", CsvDialect(), ["line 2, column index 2: value 'x' under an empty header name"]),
    ("a,b\n1,2\n", CsvDialect(time_column="when"), ["no time column 'when' found", "--step SECONDS"]),
    ("a,b\n1,2\n", CsvDialect(time_column=None), ["no time column in", "--step SECONDS"]),
])
def test_wrong_dialects_of_small_files(tmp_path, text, dialect, expected):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(CsvFormatError) as error:
        read_csv(path, dialect)
    for fragment in expected:
        assert fragment in str(error.value)


def test_no_time_column_needs_a_step(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("a,b\n1,2\n3,4\n5,6\n")
    with pytest.raises(CsvFormatError, match=r"no time column 't' found.*pass --time-column NAME or --step SECONDS"):
        read_csv(path)
    assert read_csv(path, CsvDialect(step_s=1.005)).times.tolist() == [0.0, 1.005, 2.01]
    assert read_csv(path, CsvDialect(time_column=None, step_s=2.0)).times.tolist() == [0.0, 2.0, 4.0]


def test_repeated_or_earlier_times_name_the_line(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("t,a\n0,1\n1,2\n0.5,3\n")
    with pytest.raises(CsvFormatError, match=r"line 4, time column 't' \(index 0\): time 0.5 s is earlier than line 3"):
        read_csv(path)


def test_strptime_time_format_and_blank_lines_and_trailing_columns(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("when\ta\tlabel\t\t\n26/10/2022 08:17:21\t1,5\tx\t\t\n\t\t\t\t\n"
                    "26/10/2022 08:17:23\t2\ty\t\t\n")
    stream = read_csv(path, CsvDialect(separator="\t", decimal=",", time_column="when",
                                       time_format="%d/%m/%Y %H:%M:%S", ignore=("label",)))
    assert stream.sensor_names == ("a",) and stream.values.ravel().tolist() == [1.5, 2.0]
    assert stream.times.tolist() == [0.0, 2.0]


def test_round_trip_is_still_bit_identical(tmp_path):
    stream = MPLSession(duration_s=30.0, seed=7).generate()
    path = tmp_path / "s.csv"
    write_csv(path, stream)
    back = read_csv(path)
    assert back.sensor_names == stream.sensor_names
    assert np.array_equal(back.values, stream.values) and np.array_equal(back.times, stream.times)
    holed = stream.values.copy()
    holed[3, 5] = np.nan
    write_csv(path, stream.with_values(holed))
    again = read_csv(path)
    assert np.array_equal(again.values, holed, equal_nan=True) and again.missing_counts()[5] == 1


def test_dialect_flags_build_one_dialect():
    parser = argparse.ArgumentParser()
    add_dialect_arguments(parser)
    assert dialect_from_args(parser.parse_args(UR3_FLAGS)) == UR3_DIALECT
    assert dialect_from_args(parser.parse_args([])) == CsvDialect()
    assert dialect_from_args(parser.parse_args(["--separator", "tab", "--step", "0.5"])) == CsvDialect(
        separator="\t", step_s=0.5)
    assert CsvDialect.from_dict(json.loads(json.dumps(UR3_DIALECT.to_dict()))) == UR3_DIALECT
    with pytest.raises(ValueError, match="decimal ',' needs another separator"):
        dialect_from_args(parser.parse_args(["--decimal", ","]))


# ---------------------------------------------------------------------------- missing values
def test_missing_value_hold_holds_the_last_value():
    hold = MissingValueHold([0.0, 10.0, -1.0], [2.0, 20.0, 1.0], ["a", "b", "c"])
    nan = np.nan
    readings = np.array([[nan, 12.0, nan], [1.5, nan, nan], [nan, nan, nan], [nan, 14.0, 0.5], [0.25, nan, nan]])
    filled, missing = hold.fill(readings)
    # Before its first report a sensor reads the middle of its range; after, its last value.
    assert filled.tolist() == [[1.0, 12.0, 0.0], [1.5, 12.0, 0.0], [1.5, 12.0, 0.0], [1.5, 14.0, 0.5],
                               [0.25, 14.0, 0.5]]
    assert missing.tolist() == np.isnan(readings).tolist()
    assert hold.skip(missing).tolist() == [False, False, True, False, False]
    assert hold.missing_counts.tolist() == [3, 3, 4] and hold.skipped_readings == 1
    assert hold.reported.tolist() == [True, True, True]


def test_missing_value_hold_per_reading_equals_per_batch_and_state_round_trips():
    rng = np.random.default_rng(3)
    readings = rng.normal(size=(200, 4))
    readings[rng.random(readings.shape) < 0.3] = np.nan
    readings[17] = np.nan
    batch = MissingValueHold([-3.0] * 4, [3.0] * 4)
    filled_batch, _ = batch.fill(readings)
    one = MissingValueHold([-3.0] * 4, [3.0] * 4)
    rows = []
    for k, reading in enumerate(readings):
        if k == 100:  # saved and restored mid-stream, through JSON
            one = MissingValueHold.from_state_dict(json.loads(json.dumps(one.state_dict())))
        filled, missing = one.fill(reading)
        assert filled.shape == (4,) and missing.shape == (4,)
        rows.append(filled)
    assert np.array_equal(np.array(rows), filled_batch) and not np.isnan(filled_batch).any()
    assert one.missing_counts.tolist() == batch.missing_counts.tolist() == np.isnan(readings).sum(axis=0).tolist()
    assert one.skipped_readings == batch.skipped_readings >= 1
    assert np.array_equal(one.held, batch.held) and one.reported.tolist() == batch.reported.tolist()


def test_nothing_is_held_across_a_gap():
    stream = SensorStream([[1.0, 8.0], [np.nan, 6.0], [np.nan, 7.0], [2.0, np.nan]], [0.0, 1.0, 2.0, 900.0], ("a", "b"))
    filled, hold = fill_missing(stream, MissingValueHold([0.0, 0.0], [10.0, 10.0]))
    assert filled.values.tolist() == [[1.0, 8.0], [1.0, 6.0], [1.0, 7.0], [2.0, 5.0]]  # b: its middle after the gap
    assert hold.missing_counts.tolist() == [2, 1]


def test_missing_value_hold_refuses_a_sensor_without_any_value():
    stream = SensorStream([[1.0, np.nan], [2.0, np.nan]], [0.0, 1.0], ("a", "b"))
    with pytest.raises(ValueError, match="'b' have no value"):
        MissingValueHold.for_stream(stream)


# ---------------------------------------------------------------------------- time gaps
def test_gaps_split_a_stream_into_segments_with_their_periods():
    from engine.datasets import Period

    times = np.array([0.0, 1.0, 2.0, 3.0, 100.0, 101.0, 102.0, 500.0])
    stream = SensorStream(np.arange(8.0)[:, None], times, ("a",), [Period("p", 2, 6)])
    assert [(gap.index, gap.seconds) for gap in stream.gaps()] == [(4, 97.0), (7, 398.0)]
    parts = stream.segments()
    assert [part.values.ravel().tolist() for part in parts] == [[0, 1, 2, 3], [4, 5, 6], [7]]
    assert [part.periods for part in parts] == [[Period("p", 2, 4)], [Period("p", 0, 2)], []]
    assert segment_slices(times, max_gap_s=200.0) == [slice(0, 7), slice(7, 8)]
    assert find_gaps(times, max_gap_s=1000.0) == []
    with pytest.raises(ValueError, match="times must increase"):
        find_gaps([0.0, 1.0, 1.0])


# ---------------------------------------------------------------------------- calibrate, end to end
SMALL = {"HORDEWATCH_ENGINE_PROTOTYPES": "400", "HORDEWATCH_HISTOGRAM_EVERY_STEPS": "25",
         "HORDEWATCH_BASELINE_WARMUP_STEPS": "300", "HORDEWATCH_BASELINE_SPAN_STEPS": "600",
         "HORDEWATCH_DETECTION_WINDOW_SNAPSHOTS": "5"}


@pytest.fixture(scope="module")
def calibrated_ur3(ur3_path, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ur3-calibration")
    ranges, out = folder / "ranges.json", folder / "calibration.json"
    done = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "--data", str(ur3_path), *UR3_FLAGS,
                           "--ranges-from-data", "--save-ranges", str(ranges), "--out", str(out)],
                          cwd=folder, text=True, capture_output=True, env={**os.environ, **SMALL}, timeout=120)
    assert done.returncode == 0, done.stderr
    return done, json.loads(ranges.read_text()), json.loads(out.read_text())


def test_calibrate_reads_the_ur3_file_and_prints_and_saves_its_ranges(calibrated_ur3, ur3):
    done, saved, calibration = calibrated_ur3
    names = [sensor["name"] for sensor in saved["sensors"]]
    assert names == list(ur3.sensor_names)
    for index, sensor in enumerate(saved["sensors"]):
        assert sensor["low"] == float(np.nanmin(ur3.values[:, index]))
        assert sensor["high"] == float(np.nanmax(ur3.values[:, index]))
        assert f"#   {sensor['name']}: low {sensor['low']!r}, high {sensor['high']!r}" in done.stdout
    assert "HORDEWATCH_DETECTION_THRESHOLD=" in done.stdout
    # The hours are the recording's, at its own 1 s step, without the 5-hour gap.
    learned = ur3.n_steps - int(np.isnan(ur3.values).all(axis=1).sum())
    assert 0 < calibration["hours"] < learned * ur3.sample_period_s / 3600
    assert calibration["snapshots_per_hour"] == pytest.approx(3600 / (25 * ur3.sample_period_s), rel=1e-3)
    # It said what it read and which settings it learned with, and where they came from.
    assert "2 gap(s)" in done.stderr and "18814 s before reading" in done.stderr
    assert "reading(s) with every sensor missing skipped" in done.stderr
    assert "engine_prototypes=400 (env)" in done.stderr and "detection_attribution_ratio=0.5 (default)" in done.stderr


def test_the_saved_ranges_register_a_device(calibrated_ur3, server):
    _, saved, _ = calibrated_ur3
    device, _ = server.create_device("ur3-from-calibrate", **saved)
    assert [(s["name"], s["low"], s["high"]) for s in device["sensors"]] == [
        (s["name"], s["low"], s["high"]) for s in saved["sensors"]]


# ---------------------------------------------------------------------------- reproduce and the bench
def test_reproduce_data_takes_the_dialect_flags(ur3_path, tmp_path):
    from engine.paper.cli import parse_args, prepared_data
    from engine.paper.streams import load_stream

    args = parse_args(["--tiny", "--data", str(ur3_path), "--out", str(tmp_path), *UR3_FLAGS])
    assert dialect_from_args(args) == UR3_DIALECT
    lines = []
    copy = prepared_data(args.data, dialect_from_args(args), tmp_path, log=lines.append)
    ur3 = read_csv(ur3_path, UR3_DIALECT)
    assert Path(copy).parent == tmp_path / "data"
    assert f"{int(ur3.missing_counts().sum())} missing value(s)" in lines[0] and "2 gap(s)" in lines[0]
    stream = load_stream({"kind": "csv", "path": copy, "seed": 0, "fault": None})
    assert stream.sensor_names == ur3.sensor_names and not np.isnan(stream.values).any()
    assert stream.n_steps == ur3.n_steps - int(np.isnan(ur3.values).all(axis=1).sum())
    with pytest.raises(CsvFormatError, match="pass --separator ';'"):
        prepared_data(str(ur3_path), CsvDialect(), tmp_path, log=lines.append)


def test_bench_data_reads_recorded_mpl_sessions(tmp_path):
    from dataclasses import replace

    from bench import detection_streams as streams
    from engine.profile import EngineProfile

    stream = MPLSession(duration_s=300.0, seed=5).generate()
    holed = stream.values.copy()
    holed[10, 3] = np.nan
    holed[11] = np.nan
    plain = tmp_path / "plain.csv"
    write_csv(plain, stream.with_values(holed))
    # The same session in a ';' / decimal-comma dialect.
    semicolon = tmp_path / "session.csv"
    semicolon.write_text(plain.read_text().replace(",", ";").replace(".", ","))
    calibration = tmp_path / "calibration.csv"
    calibration.write_text(semicolon.read_text())
    dialect = CsvDialect(separator=";", decimal=",")
    recorded = streams.load_recording({"path": str(semicolon), "dialect": dialect.to_dict()})
    assert recorded.n_steps == stream.n_steps - 1 and not np.isnan(recorded.values).any()
    assert np.array_equal(recorded.values[:10], stream.values[:10])
    config = streams.BenchConfig(warmup_steps=100, span_steps=100, window=2, snapshot_every=25, fault_minutes=1.0)
    config, recordings = streams.recorded_sessions(config, [str(semicolon)], [str(calibration)], dialect)
    assert config.step_s == pytest.approx(0.265) and config.eval_seeds == (1,) and config.calibration_seeds == (101,)
    assert recordings[1]["path"] == str(semicolon)
    small = replace(config, profile=EngineProfile(prototypes=200, active_ratio=0.06))
    faults = streams.draw_faults(small, 1, recorded.n_steps)
    session = streams.run_session(small, 1, 0.0, faults, recordings[1])
    assert session["n_steps"] == recorded.n_steps and session["hours"] == pytest.approx(
        recorded.n_steps * 0.265 / 3600, rel=1e-3)
    assert len(session["branches"]) == len(faults) and len(session["healthy"]["snapshot_index"]) > 0
    with pytest.raises(ValueError, match="the MPL's 108"):
        streams.load_recording({"path": str(UR3_PATH), "dialect": UR3_DIALECT.to_dict()})
