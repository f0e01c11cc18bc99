"""The detection benchmark's machinery on a tiny configuration (bench/detection.py).

Short sessions and a small coder, so that it runs in seconds; the figures it produces are
not the benchmark's, but the checks could fail: a broken fault must be detected (and named)
by the step-size method, a healthy run must raise fewer alerts than the fault runs.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.coding import SelectiveKanervaCoder
from engine.mpl import SENSOR_GROUPS, MPLSession

BENCH = Path(__file__).resolve().parents[1] / "bench" / "detection.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_detection", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


bench = _load_bench()

TINY = bench.BenchConfig(
    n_prototypes=400, n_active=24, snapshot_every=25, warmup_steps=500, baseline_steps=1500,
    window=5, pending_s=20.0, resolve_s=40.0, detect_within_s=600.0,
    calibration_seeds=(101, 102), calibration_hours=0.4, eval_seeds=(1,), healthy_hours=0.4,
    faults_per_category=1, fault_minutes=8.0, sweep_windows=(5,), sweep_ratios=(0.5,),
    adwin_deltas=(1e-2, 1e-4), false_alarms_per_hour=2.0,  # a tiny calibration: a looser target
)


@pytest.fixture(scope="module")
def results():
    return bench.run_benchmark(TINY, jobs=1, log=lambda message: None)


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
    assert "| step_size | broken/elbow |" in bench.markdown(results)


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


def test_faults_relative_to_range_and_branching_continue_the_healthy_run():
    faults = bench.draw_faults(TINY, seed=1, n_healthy=5000)
    assert [f.category for f in faults].count("stuck/elbow") == 1
    assert all(TINY.baseline_steps <= f.onset < 5000 for f in faults)
    stuck = next(f for f in faults if f.kind == "stuck")
    assert 0.05 <= stuck.level <= 0.95
    injected = stuck.build()
    raw = MPLSession(duration_s=60.0, seed=1).generate().values
    row = injected(stuck.onset, raw[0])
    low, high = bench.LOW[list(stuck.sensors)], bench.HIGH[list(stuck.sensors)]
    assert np.all(np.abs(row[list(stuck.sensors)] - (low + stuck.level * (high - low))) < 0.05 * (high - low))

    # A branch learns the same as the run it left, until the fault.
    coder = SelectiveKanervaCoder(n_dims=108, n_prototypes=200, n_active=12, seed=0)
    normalised = bench.normalise(raw)
    learner = bench.StreamLearner(TINY, coder)
    learner.learn(normalised[:100])
    branch = learner.clone()
    learner.learn(normalised[100:200])
    branch.learn(normalised[100:200])
    assert np.array_equal(learner.horde.step_sizes(), branch.horde.step_sizes())
    assert np.array_equal(np.asarray(learner.log_means[-1]), np.asarray(branch.log_means[-1]))


def test_batch_coding_equals_one_reading_at_a_time():
    # The service codes one reading at a time; the benchmark codes in batches for speed.
    coder = SelectiveKanervaCoder(n_dims=108, n_prototypes=4000, n_active=128, seed=0)
    normalised = bench.normalise(MPLSession(duration_s=60.0, seed=3).generate().values)[:64]
    batch = coder.encode_batch(normalised)
    assert all(np.array_equal(batch[k], coder.encode(row)) for k, row in enumerate(normalised))


def test_alert_book_follows_the_service_lifecycle():
    book = bench.AlertBook(pending_s=60.0, resolve_s=120.0)
    key = ("falling", SENSOR_GROUPS["elbow"][0])
    assert book.observe(0.0, {key}) == []          # pending
    assert book.observe(26.5, {key}) == []
    assert book.observe(53.0, {key}) == []         # held 53 s < 60 s
    assert book.observe(79.5, {key}) == [key]      # fires
    assert book.observe(106.0, {key}) == []        # already firing
    book.observe(200.0, set())                     # absent 94 s: still open
    assert key in book.open
    book.observe(226.5, set())                     # absent 120.5 s: resolved
    assert key not in book.open
