"""The detection benchmark's machinery on a tiny configuration (bench/detection.py and its
bench/detection_*.py parts).

Short sessions and a small coder, so that it runs in seconds; the figures it produces are
not the benchmark's, but the checks could fail: a broken fault must be detected (and named)
by the step-size method, a healthy run must raise fewer alerts than the fault runs, and the
re-judging of recorded snapshots must be the live HordeMonitor + AlertBook exactly.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.config import Settings
from bench import detection as bench
from bench import detection_methods as methods
from bench import detection_scoring as scoring
from bench import detection_streams as streams
from engine.alerting import AlertBook
from engine.monitoring import HordeMonitor
from engine.mpl import MPLSession
from engine.profile import EngineProfile

TINY = streams.BenchConfig(
    profile=EngineProfile(prototypes=400, active_ratio=0.06), snapshot_every=25, warmup_steps=500, span_steps=1000,
    window=5, pending_s=20.0, resolve_s=40.0, detect_within_s=600.0,
    calibration_seeds=(101, 102), calibration_hours=0.4, eval_seeds=(1,), healthy_hours=0.4,
    faults_per_category=1, fault_minutes=8.0, sweep_windows=(5,), sweep_ratios=(0.5,),
    adwin_deltas=(1e-2, 1e-4), false_alarms_per_hour=2.0,  # a tiny calibration: a looser target
)


@pytest.fixture(scope="module")
def sessions():
    return bench.learn_sessions(TINY, jobs=1, log=lambda message: None)


@pytest.fixture(scope="module")
def results(sessions):
    return bench.run_benchmark(TINY, jobs=1, log=lambda message: None, sessions=sessions)


def test_the_benchmark_runs_the_services_settings():
    config = streams.BenchConfig()
    service = Settings(_env_file=None)
    assert config.profile == service.engine_profile() and config.profile.n_active == 128
    settings = config.settings()
    for name in ("histogram_every_steps", "baseline_warmup_steps", "baseline_span_steps",
                 "detection_window_snapshots", "detection_attribution_ratio", "detection_critical_factor",
                 "detection_threshold", "detection_tail_level", "detection_tail_scale",
                 "detection_tail_excursions_per_hour", "detection_tail_snapshots_per_hour",
                 "alert_pending_seconds", "alert_resolve_seconds"):
        assert getattr(settings, name) == Settings.model_fields[name].default, name
    assert config.baseline_steps == 10_000
    device = streams.MonitoredStream.for_benchmark(TINY)
    assert isinstance(device.monitor, HordeMonitor) and isinstance(device.book, AlertBook)
    assert device.monitor.pipeline.profile == TINY.profile and device.monitor.pipeline.snapshot_every == 25
    assert device.monitor.policy.warmup_steps == 500 and device.monitor.policy.span_steps == 1000
    # No second copy of the pipeline's parts: the benchmark's own normaliser and alert book are gone.
    assert not hasattr(streams, "normalise") and not hasattr(streams, "StreamLearner")
    assert streams.AlertBook is AlertBook


def test_report_has_every_figure_for_every_method(results):
    assert set(results["methods"]) == set(bench.METHODS)
    for result in results["methods"].values():
        assert {"false_alarms", "hours", "per_hour", "per_8h"} <= set(result["healthy"])
        assert result["healthy"]["hours"] == pytest.approx((int(0.4 * 3600 / 0.265) - 1500) * 0.265 / 3600)
        for category in ("stuck/elbow", "stuck/other", "broken/elbow", "broken/other", "all"):
            row = result["faults"][category]
            assert {"detection_rate", "any_alert_rate", "delay_median_min", "delay_p90_min",
                    "delay_median_steps", "attribution_precision", "attribution_recall",
                    "kind_accuracy"} <= set(row)
        assert result["faults"]["all"]["n_faults"] == 4
    assert {"threshold", "level", "scale", "excursions_per_hour"} <= set(results["calibration"]["step_size"])
    assert results["timing"]["steps_learned"] > 0
    text = scoring.markdown(results)
    assert "| step_size | broken/elbow |" in text and "shipped threshold" in text


def test_broken_fault_detected_by_step_sizes_and_healthy_quieter(results):
    step_size = results["methods"]["step_size"]
    broken = step_size["faults"]["broken"]
    assert broken["detected"] == broken["n_faults"] == 2
    # (The kind is not checked here: with a 400-prototype coder a broken group's own
    # temperature GVF may rise first; at the service's size the benchmark reports it.)
    assert broken["kind_accuracy"] is not None
    assert broken["attribution_recall"] > 0
    # Fewer alerts per hour while healthy than while broken: every broken run alerted
    # within its 8 minutes (7.5 per hour at least).
    assert step_size["healthy"]["per_hour"] < 7.5
    for first in step_size["first_alerts"]:
        if first["category"].startswith("broken"):
            assert first["detected"] and first["delay_steps"] > 0


def test_rejudging_the_recorded_snapshots_is_the_live_monitor_and_alert_book(sessions):
    evaluation = sessions[len(TINY.calibration_seeds):]
    live = scoring.live_runs(evaluation)
    assert sum(len(fired) for run in live for fired in run["branches"]) > 0  # not vacuous: the faults fired
    assert scoring.alert_runs(TINY, evaluation, methods.StepSizeMethod(TINY, TINY.settings())) == live
    # Another window gives other alerts: the re-judging does depend on the settings it is given.
    other = scoring.alert_runs(TINY, evaluation, methods.StepSizeMethod(TINY, TINY.settings(window=3)))
    assert other != live
    healthy = evaluation[0]["healthy"]
    (baseline,) = healthy["baselines"]
    assert (baseline["version"], baseline["step_to"], baseline["step_from"]) == (1, 1500, 525)
    assert baseline["n_snapshots"] == 40  # 525 .. 1500: the snapshots after the warm-up, as the service


def test_faults_relative_to_range_and_branching_continue_the_healthy_run():
    faults = streams.draw_faults(TINY, seed=1, n_healthy=5000)
    assert [f.category for f in faults].count("stuck/elbow") == 1
    assert all(TINY.baseline_steps <= f.onset < 5000 for f in faults)
    stuck = next(f for f in faults if f.kind == "stuck")
    assert 0.05 <= stuck.level <= 0.95
    injected = stuck.build()
    stream = MPLSession(duration_s=60.0, seed=1).generate()
    row = injected(stuck.onset, stream.values[0])
    low, high = streams.LOW[list(stuck.sensors)], streams.HIGH[list(stuck.sensors)]
    assert np.all(np.abs(row[list(stuck.sensors)] - (low + stuck.level * (high - low))) < 0.05 * (high - low))

    # A branch (deep copies of the HordeMonitor, AlertBook and raw baselines) learns the same
    # as the run it left, until the fault.
    small = replace(TINY, profile=EngineProfile(prototypes=200, active_ratio=0.06))
    device = streams.MonitoredStream.for_benchmark(small)
    device.learn(stream.times[:110], stream.values[:110])
    branch = device.clone()
    assert branch.monitor is not device.monitor and branch.book is not device.book
    device.learn(stream.times[110:220], stream.values[110:220])
    branch.learn(stream.times[110:220], stream.values[110:220])
    assert device.monitor.pipeline.digest() == branch.monitor.pipeline.digest()
    assert np.array_equal(device.records()["log_means"][-4:], branch.records()["log_means"])
    assert np.array_equal(device.records()["block_log_std"][-4:], branch.records()["block_log_std"])
