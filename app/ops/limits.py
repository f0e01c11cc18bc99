"""Per-device ingest limits: a token bucket of readings per second."""

from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class TokenBucket:
    """``rate`` readings per second on average, bursts of up to ``burst`` readings.

    A message of n readings takes n tokens at once or none: it is accepted whole or
    refused whole, like every other ingest rule. ``rate <= 0`` means no limit.
    """

    rate: float
    burst: float
    tokens: float = field(init=False)
    updated: float = field(init=False)

    def __post_init__(self) -> None:
        self.tokens = float(self.burst)
        self.updated = time.monotonic()

    def _refill(self, now: float) -> None:
        self.tokens = min(float(self.burst), self.tokens + (now - self.updated) * self.rate)
        self.updated = now

    def take(self, n: int, now: float | None = None) -> float:
        """Take ``n`` tokens; 0.0 if taken, else the seconds until they would be there
        (``inf`` if ``n`` is above the burst: such a message never fits)."""
        if self.rate <= 0:
            return 0.0
        now = time.monotonic() if now is None else now
        self._refill(now)
        if n > self.burst:
            return float("inf")
        if self.tokens >= n:
            self.tokens -= n
            return 0.0
        return (n - self.tokens) / self.rate
