"""The ingest server says when its event loop was held (rover.upload.loopwatch)."""
from __future__ import annotations

import asyncio
import gc
import logging
import time

from rover.upload.loopwatch import LoopWatch


def test_a_held_loop_is_logged_with_its_duration(caplog):
    async def run() -> LoopWatch:
        async with LoopWatch(warn_ms=50) as watch:
            await asyncio.sleep(0.05)
            time.sleep(0.3)                  # a handler that blocks the loop
            await asyncio.sleep(0.05)
        return watch

    with caplog.at_level(logging.WARNING, logger="rover.ingest"):
        watch = asyncio.run(run())
    assert 0.25 < watch.worst_s < 5
    held = [r.getMessage() for r in caplog.records if "event loop held" in r.getMessage()]
    assert held and int(held[0].split()[4]) >= 250
    assert watch._on_gc not in gc.callbacks          # removed at exit


def test_a_long_collection_is_logged(caplog):
    class Cycle:
        def __init__(self):
            self.me = self

    async def run() -> None:
        async with LoopWatch(warn_ms=0.002):       # any full collection is above this
            junk = [Cycle() for _ in range(20000)]
            del junk
            gc.collect()

    with caplog.at_level(logging.WARNING, logger="rover.ingest"):
        asyncio.run(run())
    assert any("garbage collection of generation 2" in r.getMessage() for r in caplog.records)


def test_off_at_zero(caplog):
    async def run() -> None:
        async with LoopWatch(warn_ms=0):
            time.sleep(0.1)
            await asyncio.sleep(0)

    with caplog.at_level(logging.WARNING, logger="rover.ingest"):
        asyncio.run(run())
    assert not caplog.records
