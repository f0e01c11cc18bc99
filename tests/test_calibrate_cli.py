"""`hordewatch calibrate`: healthy recordings (CSV) in, the detector's settings out."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from app.config import Settings
from engine.datasets import write_csv
from engine.mpl import MPLSession
from tests.conftest import REPO

# A small engine and a short baseline, so that each recording is learned in seconds.
SMALL = {"HORDEWATCH_ENGINE_PROTOTYPES": "400", "HORDEWATCH_HISTOGRAM_EVERY_STEPS": "25",
         "HORDEWATCH_BASELINE_WARMUP_STEPS": "300", "HORDEWATCH_BASELINE_SPAN_STEPS": "600",
         "HORDEWATCH_DETECTION_WINDOW_SNAPSHOTS": "5"}


def calibrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", "calibrate", *args], cwd=REPO, text=True,
                          capture_output=True, env={**os.environ, **SMALL}, timeout=300)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recordings")
    paths = []
    for seed in (21, 22):
        path = folder / f"healthy-{seed}.csv"
        write_csv(path, MPLSession(duration_s=900.0, seed=seed).generate())
        paths.append(str(path))
    return paths


def settings_from(stdout: str) -> dict[str, str]:
    return dict(line.split("=", 1) for line in stdout.splitlines() if line.startswith("HORDEWATCH_"))


def test_healthy_recordings_give_settings_the_service_accepts(recordings, tmp_path):
    out = tmp_path / "calibration.json"
    done = calibrate("--data", *recordings, "--out", str(out))
    assert done.returncode == 0, done.stderr
    lines = settings_from(done.stdout)
    assert set(lines) == {"HORDEWATCH_DETECTION_THRESHOLD", "HORDEWATCH_DETECTION_TAIL_LEVEL",
                          "HORDEWATCH_DETECTION_TAIL_SCALE", "HORDEWATCH_DETECTION_TAIL_EXCURSIONS_PER_HOUR",
                          "HORDEWATCH_DETECTION_TAIL_SNAPSHOTS_PER_HOUR"}
    settings = Settings(**{key.removeprefix("HORDEWATCH_").lower(): value for key, value in lines.items()})
    saved = json.loads(out.read_text())
    assert settings.detection_threshold == pytest.approx(saved["threshold"], rel=1e-5)
    # The threshold is above everything the healthy recordings showed, and above the fitted level.
    assert saved["threshold"] > saved["level"] and saved["threshold"] >= saved["healthy_maximum"] * 0.9
    assert saved["snapshots_per_hour"] == pytest.approx(3600 / (25 * 0.265), rel=1e-3)

    again = calibrate("--data", *recordings)
    assert settings_from(again.stdout) == lines  # the same recordings, the same calibration


def test_a_recording_that_does_not_match_the_spec_is_refused_by_name(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("t,left_knee,right_knee\n0,1,2\n0.265,1,2\n")
    done = calibrate("--data", str(path))
    assert done.returncode != 0
    assert "left_knee" in done.stderr and "not the sensor spec" in done.stderr


def test_a_recording_too_short_for_a_baseline_is_refused(tmp_path):
    path = tmp_path / "short.csv"
    write_csv(path, MPLSession(duration_s=60.0, seed=3).generate())
    done = calibrate("--data", str(path))
    assert done.returncode != 0 and "ends before its baseline" in done.stderr


def test_a_recording_without_times_needs_the_step_and_then_calibrates_as_with_them(recordings, tmp_path):
    from engine.datasets import read_csv

    stream = read_csv(recordings[0])
    bare = tmp_path / "no-times.csv"
    write_csv(bare, stream.values, sensor_names=stream.sensor_names)  # no t column
    refused = calibrate("--data", str(bare))
    assert refused.returncode != 0
    assert "no time column 't' found" in refused.stderr and "--step SECONDS" in refused.stderr
    with_step = calibrate("--data", str(bare), "--step", "0.265", "--out", str(tmp_path / "step.json"))
    with_times = calibrate("--data", recordings[0])
    assert with_step.returncode == 0 and with_times.returncode == 0, with_step.stderr + with_times.stderr
    assert settings_from(with_step.stdout) == settings_from(with_times.stdout)
    # The step is the recording's, never the MPL's by default: at 1 s per reading the same
    # readings are 1 / 0.265 = 3.8x the hours.
    slow = calibrate("--data", str(bare), "--step", "1.0", "--out", str(tmp_path / "slow.json"))
    assert slow.returncode == 0, slow.stderr
    hours = [json.loads((tmp_path / name).read_text())["hours"] for name in ("step.json", "slow.json")]
    assert hours[1] == pytest.approx(hours[0] / 0.265, rel=1e-9)


def test_calibrate_says_which_settings_it_learned_with(recordings):
    done = calibrate("--data", recordings[0], "--false-alarms-per-8h", "2")
    assert done.returncode == 0, done.stderr
    assert "engine_prototypes=400 (env)" in done.stderr and "histogram_every_steps=25 (env)" in done.stderr
    assert "engine_gamma=0.9 (default)" in done.stderr and "false_alarms_per_8h=2 (flag)" in done.stderr
