"""The ingest socket's idle timer (app.ingest.router._IdleTimer): only the waits for a message
count, however long a message takes to handle."""

from __future__ import annotations

import asyncio

from app.ingest.router import _IdleTimer

SECONDS = 0.2


def test_the_idle_timer_counts_only_waits_and_fires_after_one_whole_wait():
    async def scenario():
        loop = asyncio.get_running_loop()
        idle = _IdleTimer(loop, SECONDS, asyncio.current_task())
        events = []
        try:
            idle.waiting_since = None  # handling a message for three periods: never idle
            await asyncio.sleep(SECONDS * 3)  # (a cancel here would raise out of the test)
            for _ in range(4):  # waits shorter than the timeout, with work between them
                idle.waiting_since = loop.time()
                await asyncio.sleep(SECONDS * 0.6)
                idle.waiting_since = None
                await asyncio.sleep(SECONDS * 0.3)
            events.append(("not fired", idle.fired))
            idle.waiting_since = started = loop.time()
            try:
                await asyncio.sleep(SECONDS * 10)
            except asyncio.CancelledError:
                asyncio.current_task().uncancel()
                events.append(("fired after", loop.time() - started))
        finally:
            idle.cancel()
        return events

    events = asyncio.run(scenario())
    assert events[0] == ("not fired", False)
    assert events[1][0] == "fired after" and SECONDS * 0.9 <= events[1][1] <= SECONDS * 5


def test_an_idle_timeout_of_0_never_fires():
    async def scenario():
        loop = asyncio.get_running_loop()
        idle = _IdleTimer(loop, 0, asyncio.current_task())
        idle.waiting_since = loop.time()
        await asyncio.sleep(SECONDS * 2)  # a cancel here would raise out of the test
        idle.cancel()
        return idle.fired

    assert asyncio.run(scenario()) is False
