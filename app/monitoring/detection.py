"""The service's detector settings turned into the engine's baseline policy (pure, no database).

The policy itself, its baseline rules and its conditions are :mod:`engine.monitoring`'s:
the learner, ``hordewatch calibrate`` and the detection benchmark run the same code.
"""

from __future__ import annotations

from app.config import Settings
from engine.detection import StepSizeDivergence
from engine.monitoring import BaselinePolicy, tail_from_values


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
