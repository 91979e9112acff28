"""Engines: what runs the per-tile step (seed and refine a window) of vision.backend.pipeline.

An engine has ``open_seeds(plan, say, detector) -> description`` (where the seeds come from, its
notes appended to ``plan.notes``), ``map(plan, jobs)`` yielding ``(job, TileOut)`` in the order of
``jobs`` (the join step is serial, in strip order, so every engine writes the same files) and
``close_seeds()``. ``local`` is today's path, in-process; ``ray`` (vision.backend.ray_engine)
runs the step as Ray tasks on a cluster.
"""
from __future__ import annotations

from typing import Callable, Iterator

from vision.backend.pipeline import RunPlan, TileJob, TileOut
from vision.backend.seeding import DetectorFactory, seed_source

ENGINES = ("local", "ray")


class LocalEngine:
    """Every tile in this process, one after another (no Ray needed)."""

    def __init__(self) -> None:
        self._source = None

    def open_seeds(self, plan: RunPlan, say: Callable[[str], None], detector: DetectorFactory | None) -> str:
        self._source = seed_source(plan.bundle, plan.opts.variant, plan.cfg, say, plan.notes, detector,
                                   plan.opts.model, plan.opts.detect_afresh)
        return self._source.description

    def map(self, plan: RunPlan, jobs: Iterator[TileJob]) -> Iterator[tuple[TileJob, TileOut]]:
        step = plan.step
        for job in jobs:
            yield job, step(self._source, job)

    def close_seeds(self) -> None:
        close = getattr(self._source, "close", None)
        if callable(close):
            close()
        self._source = None

    def close(self) -> None:
        self.close_seeds()

    def __enter__(self) -> "LocalEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
