"""On-board crack detection behind the stitcher.

The stitcher calls :meth:`DetectWorker.on_stretch` with every finished piece of strip; the call
only enqueues (bounded queue, a full queue drops the stretch and says so), so capture, stitching
and motor control never wait for the model. A worker thread tiles each stretch at the model's
size, merges instances into physical cracks and appends one line per instance to
``<bundle>/detections.jsonl``. A crack that continues from the previous stretch keeps its
``crack_id``; a new ``crack_id`` is told to the operator at once (notify callback and a
``detection`` event).

A missing, unreadable or incompatible model raises :class:`~core.errors.ModelError` from the
constructor, so the daemon can run capture-only and say so.
"""
from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from core.config import DetectConfig
from core.errors import VisionError
from vision.crack_measure import crack_length_px, is_speck
from vision.mask_codec import probability_encode, rle_decode, rle_encode  # noqa: F401 (rle_decode: re-exported)
from vision.no_data import fill_no_data, inner
from vision.tiling import TiledDetector, _touching
from vision.types import StripStretch
from vision.yolo_seg import Instance, YoloSegModel

DETECTIONS_FILE = "detections.jsonl"
CONTINUATION_GAP_PX = 6       # instances this close across a stretch border are one crack
REMEMBERED_INSTANCES = 64     # recent instances kept to recognise continuations


class DetectWorker:
    """Consumes StripStretch objects on its own thread; see the module doc."""

    def __init__(self, cfg: DetectConfig, bundle_dir: str | Path, log_event: Callable[[dict], None],
                 notify: Callable[[str], None]):
        self.cfg = cfg
        self.bundle_dir = Path(bundle_dir)
        self.log_event = log_event
        self.notify = notify
        # the mask probability goes into the bundle too: the offline refinement decides with it
        model = YoloSegModel(cfg.model, confidence=cfg.confidence, threads=cfg.threads, keep_probability=True)
        self.detector = TiledDetector(model, min_confidence=cfg.confidence, scales=None if cfg.multiscale else [1.0])
        self._queue: queue.Queue = queue.Queue(maxsize=cfg.queue_size)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._out = open(self.bundle_dir / DETECTIONS_FILE, "a", encoding="utf-8")
        self._recent: list[tuple[int, Instance]] = []   # (crack_id, instance in strip pixels)
        self._next_crack_id = 1
        self.counts = {"stretches": 0, "dropped": 0, "instances": 0, "cracks": 0, "specks": 0, "busy_s": 0.0}
        self.error: BaseException | None = None
        self._error_raised = False
        self._closed = False
        w, h = model.input_size
        self.log_event({"event": "note", "message": f"detector ready: {cfg.model} ({w}x{h} input)"})
        self._thread = threading.Thread(target=self._run, name="detect", daemon=True)
        self._thread.start()

    def on_stretch(self, stretch: StripStretch) -> None:
        """Hand a finished stretch over; never blocks (a full queue drops it, logged).

        A failure of the detector thread is raised here (and at close), so the daemon
        faults on it instead of driving on believing it detects."""
        self._raise_pending()
        if self._closed:
            return
        try:
            self._queue.put_nowait(stretch)
        except queue.Full:
            with self._lock:
                self.counts["dropped"] += 1
            self.log_event({"event": "dropped", "what": "detect", "stretch": stretch.index,
                            "queue": self._queue.maxsize})

    def status(self) -> dict:
        with self._lock:
            return {**self.counts, "queued": self._queue.qsize(), "error": repr(self.error) if self.error else None}

    def _run(self) -> None:
        while not (self._stop.is_set() and self._queue.empty()):
            try:
                stretch = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            try:
                self._process(stretch)
            except Exception as e:  # handed to the caller by on_stretch()/close()
                self.error = e
                self.log_event({"event": "fault", "error": type(e).__name__,
                                "message": f"detector failed on stretch {stretch.index}: {e}"})
                with self._lock:
                    self.counts["stretches"] += 1
                return
            with self._lock:
                self.counts["stretches"] += 1
                self.counts["busy_s"] += time.perf_counter() - t0

    def _process(self, stretch: StripStretch) -> None:
        # no-data as plain road, and nothing kept along its edge (vision.no_data)
        image = fill_no_data(stretch.image, stretch.valid)
        usable = inner(stretch.valid, self.cfg.edge_mm / stretch.mm_per_px)
        instances = self.detector.detect(image, stretch.valid)
        for inst in instances:
            x0, y0, x1, y1 = inst.box
            seen = usable[y0:y1, x0:x1]
            mask = inst.mask & seen
            if not mask.any():
                continue
            prob = None if inst.probability is None else np.where(seen, inst.probability, 0).astype(np.float32)
            strip_inst = Instance((x0 + stretch.u0, y0 + stretch.v0, x1 + stretch.u0, y1 + stretch.v0),
                                  mask, inst.confidence, inst.class_id, prob)
            length_px = crack_length_px(mask)
            if length_px * stretch.mm_per_px < self.cfg.min_length_mm:
                with self._lock:
                    self.counts["specks"] += 1
                continue
            crack_id, is_new = self._crack_id(strip_inst)
            rec = self._record(stretch, strip_inst, crack_id, length_px)
            self._out.write(json.dumps(rec, separators=(",", ":")) + "\n")
            self._out.flush()
            with self._lock:
                self.counts["instances"] += 1
                self.counts["cracks"] += int(is_new)
            if is_new:
                msg = (f"crack {crack_id} at chainage {rec['chainage_m']:.2f} m, lateral "
                       f"{rec['lateral_m']:+.2f} m, ~{rec['length_m']:.2f} m long (conf {rec['confidence']:.2f})")
                self.log_event({"event": "detection", "crack_id": crack_id, "chainage_m": rec["chainage_m"],
                                "lateral_m": rec["lateral_m"], "length_m": rec["length_m"],
                                "confidence": rec["confidence"]})
                self.notify(msg)

    def _crack_id(self, inst: Instance) -> tuple[int, bool]:
        for crack_id, old in reversed(self._recent):
            if _touching(old, inst, CONTINUATION_GAP_PX):
                self._remember(crack_id, inst)
                return crack_id, False
        crack_id = self._next_crack_id
        self._next_crack_id += 1
        self._remember(crack_id, inst)
        return crack_id, True

    def _remember(self, crack_id: int, inst: Instance) -> None:
        self._recent.append((crack_id, inst))
        del self._recent[:-REMEMBERED_INSTANCES]

    @staticmethod
    def _record(stretch: StripStretch, inst: Instance, crack_id: int, length_px: float) -> dict:
        x0, y0, x1, y1 = inst.box
        ys, xs = np.nonzero(inst.mask)
        centroid = np.array([[xs.mean() + x0, ys.mean() + y0]])
        run_xy = stretch.pixel_to_run(centroid)[0]
        length_m = length_px * stretch.mm_per_px / 1000.0
        rec = {"t_ns": int(stretch.t_ns), "stretch": int(stretch.index), "crack_id": crack_id,
               "bbox_px": [x0, y0, x1, y1],
               "mask": {"format": "rle", "size": [y1 - y0, x1 - x0], "counts": rle_encode(inst.mask)},
               "confidence": round(float(inst.confidence), 4),
               "chainage_m": round(float(run_xy[0]), 4), "lateral_m": round(float(run_xy[1]), 4),
               "length_m": round(length_m, 4), "area_px": int(inst.mask.sum()),
               "speck": is_speck(length_m * 1000.0, float(inst.confidence))}
        if inst.probability is not None:
            rec["probability"] = probability_encode(inst.probability)
        return rec

    def close(self, timeout_s: float = 30.0) -> None:
        """Finish the queued stretches (bounded by timeout_s), then release the file and model."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self.log_event({"event": "note", "message": f"detector still busy after {timeout_s:.0f} s at close; "
                                                        f"{self._queue.qsize()} stretches not detected"})
        self._out.close()
        self.detector.close()
        self.log_event({"event": "note", "message": "detector closed", **self.status()})
        self._raise_pending()

    def _raise_pending(self) -> None:
        if self.error is not None and not self._error_raised:
            self._error_raised = True
            raise VisionError(f"crack detector failed: {type(self.error).__name__}: {self.error}") from self.error

    def __enter__(self) -> "DetectWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
