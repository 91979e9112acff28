"""Pacing for the upload client: a bandwidth limit and exponential back-off with jitter."""
from __future__ import annotations

import asyncio
import random
import time


class RateLimiter:
    """Spreads bytes so the long-run rate stays at ``rate_bps``; a burst of at most ``burst_s`` is allowed."""

    def __init__(self, rate_bps: float | None, burst_s: float = 0.05):
        if rate_bps is not None and rate_bps <= 0:
            raise ValueError("rate_bps must be positive")
        self.rate_bps = rate_bps
        self.burst_s = burst_s
        self._t_free = time.monotonic()

    async def take(self, nbytes: int) -> None:
        if not self.rate_bps:
            return
        now = time.monotonic()
        # idle time does not build up credit beyond the burst: the limit holds after a stall too
        self._t_free = max(self._t_free, now - self.burst_s) + nbytes / self.rate_bps
        if self._t_free > now:
            await asyncio.sleep(self._t_free - now)


class Backoff:
    """Delays ``base_s * 2**n`` (capped, with +-25 % jitter) for the n-th consecutive failure."""

    def __init__(self, base_s: float = 0.25, max_s: float = 30.0, max_failures: int = 10):
        self.base_s = base_s
        self.max_s = max_s
        self.max_failures = max_failures
        self.failures = 0
        self.total_retries = 0

    def reset(self) -> None:
        self.failures = 0

    @property
    def exhausted(self) -> bool:
        return self.failures >= self.max_failures

    async def wait(self) -> None:
        delay = min(self.max_s, self.base_s * (2 ** self.failures)) * random.uniform(0.75, 1.25)
        self.failures += 1
        self.total_retries += 1
        await asyncio.sleep(delay)
