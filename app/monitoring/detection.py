"""The service's settings turned into the engine's pipeline and detectors (pure, no database).

:func:`monitor_for` is how every device's :class:`engine.monitoring.HordeMonitor` is built:
by the learner (``app/learning/learner.py``), ``hordewatch calibrate`` and the detection
benchmark alike.

The policy itself, its baseline rules and its conditions are :mod:`engine.monitoring`'s:
the learner, ``hordewatch calibrate`` and the detection benchmark run the same code.
"""

from __future__ import annotations

from app.config import Settings
from engine.detection import StepSizeDivergence
from engine.monitoring import BaselinePolicy, HordeMonitor, checks_for, residuals_for, tail_from_values
from engine.pipeline import HordePipeline
from engine.profile import EngineProfile
from engine.reading_checks import ReadingChecks
from engine.residuals import TDResidualMonitor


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


def residuals_from_settings(pipeline: HordePipeline, settings: Settings) -> TDResidualMonitor | None:
    """The TD-error residual monitor a device gets (``HORDEWATCH_RESIDUAL_*``); None when disabled,
    and for a device of fewer than three sensors (each residual is judged relative to the median
    sensor's, which with one or two cancels nothing: the monitor refuses them, and a learner must
    not die of a setting the server accepted)."""
    if not settings.residual_enabled or pipeline.horde.n_gvfs < 3:
        return None
    return residuals_for(pipeline, window_s=settings.residual_window_seconds,
                         attribution_ratio=settings.residual_attribution_ratio,
                         min_coverage=settings.residual_min_coverage, min_samples=settings.residual_min_samples,
                         spread_floor=settings.residual_spread_floor,
                         min_relative_scale=settings.residual_min_relative_scale,
                         spread_min_relative_scale=settings.residual_spread_min_relative_scale,
                         flat_spread_ratio=settings.residual_flat_spread_ratio)


def checks_from_settings(pipeline: HordePipeline, settings: Settings) -> ReadingChecks | None:
    """The reading checks a device gets (``HORDEWATCH_READING_CHECKS_*``), over its registered
    ranges; None when disabled."""
    if not settings.reading_checks_enabled:
        return None
    return checks_for(pipeline, stuck_floor_s=settings.reading_checks_stuck_floor_seconds,
                      stuck_factor=settings.reading_checks_stuck_factor,
                      missing_floor_s=settings.reading_checks_missing_floor_seconds,
                      missing_factor=settings.reading_checks_missing_factor)


def monitor_for(sensors: list[dict], settings: Settings, profile: EngineProfile | None = None) -> HordeMonitor:
    """A new device's pipeline and detectors under these settings, as the service's learner builds
    them (``profile``: the device's engine profile; default ``settings.engine_profile()``): the
    step-size baseline policy, and unless disabled the TD-error residuals and the reading checks,
    all calibrated from the same healthy sample."""
    names = [sensor["name"] for sensor in sensors]
    pipeline = HordePipeline([sensor["low"] for sensor in sensors], [sensor["high"] for sensor in sensors],
                             settings.engine_profile() if profile is None else profile, names,
                             snapshot_every=settings.histogram_every_steps,
                             max_gap_s=settings.max_gap_seconds)
    return HordeMonitor(pipeline, policy_from_settings(names, settings),
                        residuals=residuals_from_settings(pipeline, settings),
                        checks=checks_from_settings(pipeline, settings),
                        residual_margin=settings.residual_threshold_margin,
                        residual_floor=settings.residual_threshold_floor,
                        settle_s=settings.residual_settle_seconds,
                        residual_calibration_s=settings.residual_calibration_seconds)
