"""Say when the ingest server's event loop was held: every vehicle's requests wait behind it.

Two sources are watched: a timer that should fire every ``period_s`` (its lateness is the time
the loop was busy or starved of the CPU), and the garbage collector's pauses (a full collection
over tens of thousands of uploads' objects stops every thread). Both are logged at WARNING
above ``warn_ms``, so a slow request in the field can be traced to what held the loop.
"""
from __future__ import annotations

import asyncio
import gc
import logging
import time

log = logging.getLogger("rover.ingest")


class LoopWatch:
    """``async with LoopWatch(warn_ms)``: watch the running loop and the collector until exit."""

    def __init__(self, warn_ms: float, period_s: float = 0.02):
        self.warn_s = warn_ms / 1000.0
        self.period_s = period_s
        self.worst_s = 0.0                # the longest hold seen, for tests and the stop log
        self._task: asyncio.Task | None = None
        self._gc_started = 0.0

    async def __aenter__(self) -> "LoopWatch":
        if self.warn_s > 0:
            self._task = asyncio.create_task(self._watch())
            gc.callbacks.append(self._on_gc)
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        if self._task is None:
            return
        gc.callbacks.remove(self._on_gc)
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        self._task = None

    async def _watch(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(self.period_s)
            late_s = loop.time() - t0 - self.period_s
            self.worst_s = max(self.worst_s, late_s)
            if late_s > self.warn_s:
                log.warning("event loop held for %.0f ms", 1000 * late_s)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_started = time.perf_counter()
            return
        pause_s = time.perf_counter() - self._gc_started
        if pause_s > self.warn_s / 2:
            log.warning("garbage collection of generation %d held every thread for %.0f ms (%d collected)",
                        info.get("generation", -1), 1000 * pause_s, info.get("collected", 0))
