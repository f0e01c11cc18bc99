"""How fast this machine runs Python right now: one line for every benchmark's header.

A shared or throttled host can run the same code two to four times slower from one day to the
next (this one, 2026-12-17: a 10^6-step loop took 62 ms in one minute and 330 in another). A figure is only comparable with another
measured at a similar speed, so each benchmark prints this beside its load average.
"""

from __future__ import annotations

import time


def python_loop_ms(steps: int = 1_000_000, repeats: int = 9) -> list[float]:
    """Wall milliseconds of each of ``repeats`` runs of ``steps`` additions in a pure-Python loop."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        total = 0
        for step in range(steps):
            total += step
        times.append((time.perf_counter() - started) * 1e3)
    return times


def speed_line() -> str:
    times = sorted(python_loop_ms())
    return (f"machine speed: a 10^6-step Python loop in {times[0]:.0f} ms best, {times[len(times) // 2]:.0f} median, "
            f"{times[-1]:.0f} worst of {len(times)} (lower is faster)")
