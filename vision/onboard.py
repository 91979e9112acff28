"""On-board vision: the strip built incrementally while the rover drives.

The daemon's vision worker calls :meth:`OnboardVision.process` from its own thread (behind
a bounded queue), one captured frame at a time with the latest odometry and pose. Finished
stretches of strip go to the detector (``vision.detect_worker.DetectWorker`` when
``cfg.vision.detect.enabled``, or any ``on_stretch`` callback given).
"""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

from drivers.base import Frame, Odometry, Pose
from core.config import RoverConfig
from core.errors import VisionError
from vision.camera_model import CameraModel
from vision.stitch import Placement, Stitcher
from vision.types import StripStretch


class OnboardVision:
    def __init__(self, cfg: RoverConfig, bundle_dir: Path, camera: CameraModel,
                 log_event: Callable[[dict], None], notify: Callable[[str], None],
                 on_stretch: Callable[[StripStretch], None] | None = None):
        self.cfg = cfg
        self.log_event = log_event
        self.notify = notify
        self._detector = None
        if on_stretch is None and cfg.vision.detect.enabled:
            try:
                mod = importlib.import_module("vision.detect_worker")
            except ModuleNotFoundError as e:
                if e.name != "vision.detect_worker":
                    raise
                raise VisionError("vision.detect.enabled is true but the on-board detector "
                                  "(vision/detect_worker.py) is not installed; set vision.detect.enabled: false "
                                  "to run stitching only") from e
            self._detector = mod.DetectWorker(cfg.vision.detect, Path(bundle_dir), log_event, notify)
            on_stretch = self._detector.on_stretch
        self._stitcher = None
        try:
            if cfg.vision.stitch.enabled:
                self._stitcher = Stitcher(cfg.vision.stitch, camera, bundle_dir,
                                          on_stretch=on_stretch, on_seam=self._seam)
        except Exception:
            self._close_detector()
            raise
        self._closed = False

    def _seam(self, pl: Placement) -> None:
        self.log_event({"event": "seam", "index": pl.index, "frame_t_ns": pl.t_ns,
                        "skipped": pl.H is None, "reason": pl.reason})

    def process(self, frame: Frame, odometry: Odometry, pose: Pose) -> None:
        """Stitch one frame; odometry distance is carried forward to the frame's timestamp."""
        if self._closed:
            raise VisionError("on-board vision is closed")
        if self._stitcher is None:
            return
        dt_s = (frame.t_ns - odometry.t_ns) * 1e-9
        # the reply may be up to one polling period away from the exposure: extrapolate at its speed
        odo_m = odometry.distance_m + odometry.speed_mps * max(-0.5, min(0.5, dt_s))
        image = frame.image if frame.image is not None and frame.image.size else None
        self._stitcher.add(frame.seq, frame.t_ns, image, odo_m, pose.heading_rad,
                           problem="" if image is not None else "empty frame")

    @property
    def counts(self) -> dict:
        return dict(self._stitcher.counts) if self._stitcher else {}

    def detector_counts(self) -> dict:
        """The on-board detector's counts so far (cracks, instances, specks, ...); {} without one."""
        d = self._detector
        return dict(d.status()) if d is not None else {}

    def _close_detector(self) -> None:
        if self._detector is not None:
            det, self._detector = self._detector, None
            det.close()

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            if self._stitcher is not None:
                self._stitcher.close()
                c = self._stitcher.counts
                self.log_event({"event": "note", "message": "strip closed", **c})
        finally:
            self._close_detector()

    def __enter__(self) -> "OnboardVision":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
