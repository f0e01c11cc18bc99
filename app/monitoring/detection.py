"""The service's settings turned into the engine's pipeline and baseline policy (pure, no database).

:func:`monitor_for` is how every device's :class:`engine.monitoring.HordeMonitor` is built:
by the learner (``app/learning/learner.py``), ``hordewatch calibrate`` and the detection
benchmark alike.

The policy itself, its baseline rules and its conditions are :mod:`engine.monitoring`'s:
the learner, ``hordewatch calibrate`` and the detection benchmark run the same code.
"""

from __future__ import annotations

from app.config import Settings
from engine.detection import StepSizeDivergence
from engine.monitoring import BaselinePolicy, HordeMonitor, tail_from_values
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile


def policy_from_settings(sensor_names: list[str], settings: Settings) -> BaselinePolicy:
    """The baseline policy and detector a device gets under these settings."""
    tail = tail_from_values(
        threshold=settings.detection_threshold, level=settings.detection_tail_level,
        scale=settings.detection_tail_scale, excursions_per_hour=settings.detection_tail_excursions_per_hour,
        snapshots_per_hour=settings.detection_tail_snapshots_per_hour,
    )
    detector = StepSizeDivergence(window=settings.detection_window_snapshots, threshold=settings.detection_threshold,
                                  attribution_ratio=settings.detection_attribution_ratio, tail=tail)
    return BaselinePolicy(sensor_names, detector, warmup_steps=settings.baseline_warmup_steps,
                          span_steps=settings.baseline_span_steps,
                          critical_factor=settings.detection_critical_factor)


def monitor_for(sensors: list[dict], settings: Settings, profile: EngineProfile | None = None) -> HordeMonitor:
    """A new device's pipeline and detector under these settings, as the service's learner builds
    them (``profile``: the device's engine profile; default ``settings.engine_profile()``)."""
    names = [sensor["name"] for sensor in sensors]
    pipeline = HordePipeline([sensor["low"] for sensor in sensors], [sensor["high"] for sensor in sensors],
                             settings.engine_profile() if profile is None else profile, names,
                             snapshot_every=settings.histogram_every_steps,
                             max_gap_s=settings.max_gap_seconds)
    return HordeMonitor(pipeline, policy_from_settings(names, settings))
