"""Calibrating the detector's threshold on a robot's own healthy recordings (``hordewatch calibrate``).

Each recording is learned exactly as the service learns a device's stream: through
:class:`engine.monitoring.HordeMonitor`, built as the learner builds it (the engine profile
``settings.engine_profile()``, the snapshot cadence ``histogram_every_steps``, and the
baseline policy and detector of :func:`app.monitoring.detection.policy_from_settings`). The
device statistics after each recording's baseline go to
:func:`engine.detection.calibrate_threshold`.
"""

from __future__ import annotations

import numpy as np

from app.config import Settings
from app.monitoring.detection import monitor_for
from engine.datasets import SensorStream
from engine.detection import TailCalibration, calibrate_threshold

#: Readings learned per batch (learn_batch codes them in one go; memory stays bounded).
CHUNK_READINGS = 2048


class CalibrationError(ValueError):
    """A recording cannot be used for calibration (the message says why)."""


def healthy_device_statistics(stream: SensorStream, sensors: list[dict], settings: Settings) -> np.ndarray:
    """The device statistic at every snapshot after the baseline of one healthy recording."""
    names = [sensor["name"] for sensor in sensors]
    if list(stream.sensor_names) != names:
        missing = [name for name in names if name not in stream.sensor_names]
        extra = [name for name in stream.sensor_names if name not in names]
        raise CalibrationError(f"the recording's columns are not the sensor spec's, in order "
                               f"(missing: {missing[:5]}, not in the spec: {extra[:5]})")
    monitor = monitor_for(sensors, settings)
    statistics = []
    for start in range(0, stream.n_steps, CHUNK_READINGS):
        stop = start + CHUNK_READINGS
        for reading in monitor.learn_batch(stream.times[start:stop], stream.values[start:stop]):
            if reading.observation is not None and reading.observation.score is not None:
                statistics.append(reading.observation.score.device_statistic)
    return np.asarray(statistics)


def calibrate(streams: list[SensorStream], sensors: list[dict], settings: Settings,
              false_alarms_per_hour: float) -> TailCalibration:
    """The threshold for ``false_alarms_per_hour`` from healthy recordings of one kind of robot."""
    runs, hours = [], 0.0
    for stream in streams:
        statistics = healthy_device_statistics(stream, sensors, settings)
        if statistics.size == 0:
            needed = settings.baseline_warmup_steps + settings.baseline_span_steps
            raise CalibrationError(f"a recording of {stream.n_steps} readings ends before its baseline: "
                                   f"it needs more than {needed} readings (warm-up + span)")
        step_s = float(np.median(np.diff(stream.times))) if stream.n_steps > 1 else 0.0
        if not step_s > 0:
            raise CalibrationError("the recording's times must increase")
        runs.append(statistics)
        hours += statistics.size * settings.histogram_every_steps * step_s / 3600
    return calibrate_threshold(runs, hours, false_alarms_per_hour)


def settings_lines(tail: TailCalibration) -> list[str]:
    """The environment lines that make the service use this calibration."""
    return [
        f"HORDEWATCH_DETECTION_THRESHOLD={tail.threshold:.6g}",
        f"HORDEWATCH_DETECTION_TAIL_LEVEL={tail.level:.6g}",
        f"HORDEWATCH_DETECTION_TAIL_SCALE={tail.scale:.6g}",
        f"HORDEWATCH_DETECTION_TAIL_EXCURSIONS_PER_HOUR={tail.excursions_per_hour:.6g}",
        f"HORDEWATCH_DETECTION_TAIL_SNAPSHOTS_PER_HOUR={tail.snapshots_per_hour:.6g}",
    ]
