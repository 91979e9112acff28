"""``engine: ray``: the per-tile step of vision.backend.pipeline as Ray tasks on a cluster.

The driver (rover-hfr, on the host that holds the bundle) opens the strip, reads the windows one
at a time and sends each, with the detections near it, to a :class:`TileWorker` actor: one per
worker CPU, each building its seed source once (the ONNX session is loaded once per worker
process, from model bytes the driver put in the object store, never from the worker's disk).
At most ``depth`` windows per worker are in flight, so memory stays bounded whatever the run's
length. Results come back in strip order and the driver joins, measures and reports them as
engine: local does, so both write the same files.

A worker process that dies mid-tile is restarted by Ray and the tile retried (``max_restarts``,
``max_task_retries``): the step is a pure function of its input, so the result is the same.
On a named cluster (``address``) the actors are detached and named, shared by every driver
(several bundles at a time from rover-ingest) and kept between runs.
"""
from __future__ import annotations

import collections
import hashlib
import logging
import os
import socket
import tempfile
import threading
from pathlib import Path
from dataclasses import dataclass
from typing import Callable, Iterator

from core.errors import ClusterError, ModelError, RoverError, VisionError
from vision.backend.pipeline import RunPlan, TileJob, TileOut, TileStep
from vision.backend.seeding import (DetectionWindows, DetectorFactory, ShippedModel,
                                    detector_source, load_detections, model_blob, no_detector_note, seed_name)
from vision.hfr.bundle_seeds import NoSeeds
from vision.model_files import resolve_model
from vision.hfr.refine import HfrConfig

NAMESPACE = "rover-hfr"
ACTOR_PREFIX = "rover-tile-v1-"
CONNECT_TIMEOUT_S = 5.0
TASK_RETRIES = 3
MAX_SOURCES = 4           # seed sources (ONNX sessions) one worker keeps


def _ray():
    try:
        import ray
    except ImportError as e:
        raise ClusterError("engine: ray needs Ray: pip install 'rover-inspect[fleet]'") from e
    return ray


@dataclass
class SeedSpec:
    """How a worker builds its seed source when the tiles do not bring their seeds."""
    name: str
    cfg: HfrConfig
    detector: DetectorFactory | None = None
    model_name: str | None = None
    model: dict[str, bytes] | None = None      # model_blob: the file and its decode settings


class TileWorker:
    """One per worker CPU: the seed sources it built (by key), the per-tile step."""

    def __init__(self) -> None:
        self._sources: dict[str, tuple] = {}

    def pid(self) -> int:
        return os.getpid()

    def node(self) -> str:
        return _ray().get_runtime_context().get_node_id()

    def open_source(self, key: str, spec_ref: list) -> tuple[str, list[str]]:
        if key not in self._sources:
            if len(self._sources) >= MAX_SOURCES:       # a long-lived worker serves many settings
                self._close_one(next(iter(self._sources)))
            spec: SeedSpec = _ray().get(spec_ref[0])
            notes: list[str] = []
            shipped = ShippedModel(spec.model, spec.model_name) if spec.model else None
            src = detector_source(spec.name, spec.cfg, lambda m: None, notes, spec.detector,
                                  model=shipped.path if shipped else None)
            self._sources[key] = (src, notes, shipped)
        src, notes, _ = self._sources[key]
        return src.description, list(notes)

    def refine(self, step: TileStep, key: str | None, spec_ref: list | None, job: TileJob) -> TileOut:
        if job.seeds is not None:
            return step(job.seeds, job)
        self.open_source(key, spec_ref)
        return step(self._sources[key][0], job)

    def _close_one(self, key: str) -> None:
        src, _, shipped = self._sources.pop(key)
        close = getattr(src, "close", None)
        if callable(close):
            close()
        if shipped is not None:
            shipped.close()

    def close(self) -> None:
        for key in list(self._sources):
            self._close_one(key)


def resolve_auto(address: str) -> str:
    """``auto``: the cluster this host's ``ray start`` recorded (or RAY_ADDRESS), as HOST:PORT."""
    if address != "auto":
        return address
    env = os.environ.get("RAY_ADDRESS", "")
    if env and env != "auto":
        return env
    rec = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    try:
        found = rec.read_text().split()
    except OSError:
        found = []
    if not found:
        raise ClusterError("Ray address auto: no cluster started on this host (`ray start --head`), "
                           f"and RAY_ADDRESS is not set ({rec} missing)")
    return found[0]


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse at once an address where nothing answers (ray.init would retry for a minute);
    ``auto`` is checked where it points."""
    address = resolve_auto(address)
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ClusterError(f"Ray address {address!r}: expected auto or HOST:PORT")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as e:
        raise ClusterError(f"Ray address {address}: nothing answers ({e}); is `ray start --head` running there?") from e


class RayEngine:
    """Connects to the cluster at ``address`` (``auto`` or HOST:PORT), or, without one, starts a
    local Ray with ``workers`` CPUs and shuts it down on close. ``workers``: how many TileWorker
    actors (default: every CPU of the cluster; never more than it has)."""

    def __init__(self, address: str | None = None, workers: int | None = None, depth: int = 2,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S):
        ray = _ray()
        if workers is not None and workers < 1:
            raise ClusterError(f"workers {workers}: must be at least 1")
        self.address = address
        self._own = False
        self._detached = False
        self.actors: list = []
        self._lock = threading.Lock()
        try:
            if address is not None:
                address = resolve_auto(address)
                check_address(address, connect_timeout_s)
                if not ray.is_initialized():
                    ray.init(address=address, namespace=NAMESPACE, logging_level=logging.WARNING,
                             log_to_driver=False)
            elif not ray.is_initialized():
                # address "local": a new Ray of our own, never one that RAY_ADDRESS or a stale
                # /tmp/ray/ray_current_cluster points at
                os.environ.setdefault("RAY_worker_niceness", "0")     # vision.backend.cluster: why
                ray.init(address="local", num_cpus=workers or 1, namespace=NAMESPACE, include_dashboard=False,
                         logging_level=logging.WARNING, log_to_driver=False)
                self._own = True
        except ClusterError:
            raise
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ClusterError(f"Ray address {address or 'local'}: cannot connect: {e}") from e
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            self.close()
            raise ClusterError(f"Ray cluster at {address or 'local'} has no CPU to run tiles on")
        self.workers = min(workers or cpus, cpus)
        self.depth = max(1, depth)
        opts = dict(num_cpus=1, max_restarts=-1, max_task_retries=TASK_RETRIES)
        actor = ray.remote(TileWorker)
        self._detached = address is not None
        if self._detached:
            # shared by every driver of this cluster (rover-ingest's bundles) and kept between runs
            self.actors = [actor.options(**opts, name=f"{ACTOR_PREFIX}{i}", lifetime="detached", get_if_exists=True,
                                         namespace=NAMESPACE).remote() for i in range(self.workers)]
        else:
            self.actors = [actor.options(**opts).remote() for _ in range(self.workers)]
        self._load = [0] * self.workers
        self._windows: DetectionWindows | None = None
        self._spec_ref = None
        self._key: str | None = None
        self._noseeds = False

    # ---- the engine interface (vision.backend.engine) ------------------------------------
    def open_seeds(self, plan: RunPlan, say: Callable[[str], None], detector: DetectorFactory | None) -> str:
        ray = _ray()
        self._windows, self._spec_ref, self._key, self._noseeds = None, None, None, False
        det = load_detections(plan.bundle, plan.opts.variant, plan.cfg, plan.notes, plan.opts.detect_afresh)
        if det is not None:
            self._windows = DetectionWindows(det)
            return det.description
        name = seed_name(plan.opts.variant)
        spec = SeedSpec(name, plan.cfg, detector)
        if detector is None and name == "yolo":
            try:
                path = resolve_model(plan.opts.model)      # None = the shipped model
                spec.model_name, spec.model = path.name, model_blob(path)
            except ModelError as e:
                plan.notes.append(no_detector_note(name, e))
                say(plan.notes[-1])
                self._noseeds = True
                return NoSeeds.description
        pickled = ray.cloudpickle.dumps((spec.name, spec.cfg, spec.detector, spec.model_name))
        model_sha = hashlib.sha256(b"".join(spec.model.values())).hexdigest() if spec.model else ""
        self._key = hashlib.sha256(pickled + model_sha.encode()).hexdigest()
        self._spec_ref = ray.put(spec)
        desc, notes = self._get(self.actors[0].open_source.remote(self._key, [self._spec_ref]), "opening the seeds")
        for n in notes:
            plan.notes.append(n)
            say(n)
        return desc

    def map(self, plan: RunPlan, jobs: Iterator[TileJob]) -> Iterator[tuple[TileJob, TileOut]]:
        ray = _ray()
        step_ref = ray.put(plan.step)
        pending: collections.deque = collections.deque()
        limit = self.workers * self.depth
        try:
            for job in jobs:
                while len(pending) >= limit:
                    yield self._take(pending)
                if self._windows is not None:
                    h, w = job.valid.shape
                    job.seeds = self._windows(job.wu0, job.wv0, h, w)
                elif self._noseeds:
                    job.seeds = NoSeeds()
                with self._lock:
                    i = min(range(self.workers), key=self._load.__getitem__)
                    self._load[i] += 1
                spec = [self._spec_ref] if self._spec_ref is not None else None
                pending.append((job, self.actors[i].refine.remote(step_ref, self._key, spec, job), i))
            while pending:
                yield self._take(pending)
        finally:
            for _, ref, i in pending:
                try:
                    ray.cancel(ref)
                except (ray.exceptions.RayError, TypeError, ValueError):
                    pass              # already done, or not cancellable: its result is dropped
                with self._lock:
                    self._load[i] -= 1

    def close_seeds(self) -> None:
        self._windows, self._spec_ref, self._key, self._noseeds = None, None, None, False

    def close(self) -> None:
        ray = _ray()
        if ray.is_initialized() and not self._detached:
            # our actors hold a CPU each: free them for the next engine on this cluster
            try:
                ray.get([a.close.remote() for a in self.actors], timeout=30)
            except ray.exceptions.RayError:
                pass
            for a in self.actors:
                ray.kill(a)
        self.actors = []
        if self._own and ray.is_initialized():
            ray.shutdown()
        self._own = False

    def __enter__(self) -> "RayEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def worker_pids(self) -> list[int]:
        return [self._get(a.pid.remote(), "asking a worker its pid") for a in self.actors]

    def worker_nodes(self) -> list[str]:
        """The Ray node each worker runs on."""
        return [self._get(a.node.remote(), "asking a worker its node") for a in self.actors]

    # ---- helpers --------------------------------------------------------------------------
    def _take(self, pending: collections.deque) -> tuple[TileJob, TileOut]:
        job, ref, i = pending.popleft()
        try:
            out = self._get(ref, f"refining strip tile ({job.tu}, {job.tv})")
        finally:
            with self._lock:
                self._load[i] -= 1
        job.seeds = None
        return job, out

    @staticmethod
    def _get(ref, what: str):
        ray = _ray()
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            cause = e.cause
            if isinstance(cause, RoverError):
                raise cause from None
            raise VisionError(f"{what} failed on the cluster: {cause!r}") from e
        except ray.exceptions.RayError as e:
            raise ClusterError(f"{what}: the cluster lost the work ({type(e).__name__}: {e})") from e


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def engine_from_args(engine: str, address: str | None, workers: int | None):
    """The engine a command line names: ``local`` (None: run_hfr's default) or ``ray``."""
    if engine == "local":
        if address is not None or workers is not None:
            raise ClusterError("--address and --workers need --engine ray")
        return None
    if engine == "ray":
        return RayEngine(address, workers)
    raise RoverError(f"unknown engine {engine!r} (known: local, ray)")


