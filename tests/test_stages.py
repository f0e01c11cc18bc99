"""Stage totals (app.ops.stages): wall time always, the thread's CPU exactly or estimated from
one chain in ``every``."""

from __future__ import annotations

import time

import pytest

from app.ops.stages import StageTotals, clock


def busy(steps: int = 20_000) -> int:
    total = 0
    for step in range(steps):
        total += step
    return total


def measure_chains(totals: StageTotals, every: int, chains: int) -> float:
    """``chains`` of two stages (parse, then validate) around fixed work; the true CPU seconds."""
    started_cpu = time.thread_time()
    for _ in range(chains):
        started = clock(every)
        busy()
        parsed = totals.since("parse", started, 1)
        busy()
        totals.since("validate", parsed, 1)
    return time.thread_time() - started_cpu


def test_every_chain_measured_gives_the_threads_cpu():
    totals = StageTotals()
    truth = measure_chains(totals, 1, 100)
    found = totals.snapshot()
    measured = found["parse"]["cpu_seconds"] + found["validate"]["cpu_seconds"]
    assert truth * 0.9 <= measured <= truth * 1.01
    assert found["parse"]["readings"] == found["validate"]["readings"] == 100


@pytest.mark.parametrize("every", [4, 8])
def test_a_sampled_cpu_clock_estimates_the_total_and_keeps_wall_time_exact(every):
    totals = StageTotals()
    wall_started = time.perf_counter()
    truth = measure_chains(totals, every, 400)
    wall = time.perf_counter() - wall_started
    found = totals.snapshot()
    estimate = found["parse"]["cpu_seconds"] + found["validate"]["cpu_seconds"]
    # the work per chain is fixed: the estimate is within the machine's noise of the truth
    assert truth * 0.7 <= estimate <= truth * 1.3, (estimate, truth)
    # each stage about half of it (the chain is measured whole or not at all)
    assert 0.3 <= found["parse"]["cpu_seconds"] / estimate <= 0.7
    assert wall * 0.9 <= found["parse"]["seconds"] + found["validate"]["seconds"] <= wall


def test_a_chain_not_sampled_reads_no_cpu_clock_at_any_of_its_stages():
    chains = [clock(1_000_000) for _ in range(3)]
    unsampled = [started for started in chains if started[1] is None]
    assert len(unsampled) >= 2  # one call in a million reads the CPU clock
    totals = StageTotals()
    for started in unsampled:
        after = totals.since("parse", started, 1)
        assert after[1] is None and after[2] == 1_000_000
        assert totals.since("validate", after)[1] is None
    assert totals.snapshot()["parse"]["cpu_seconds"] == 0.0
    assert clock()[1] is not None  # every = 1: always
