"""Replay camera: plays a recorded bundle's frames as if they came from a live sensor.

Any minimal bundle works. Timestamps are re-based so the first frame's exposure starts at
``start()`` on ``clock``, keeping the recorded spacing; with ``camera.replay_realtime`` each
frame is held back until its time. ``seq`` is the recorded frame index, so gaps in the
recording stay gaps. A frame file that is missing, undecodable or of the wrong size is
skipped and counted in ``skipped`` (a seq gap downstream), never a crash. After the last
frame, ``capture`` waits its timeout and raises ``CameraStallError``, as a dead sensor would.
"""
from __future__ import annotations

import csv
import time
from typing import Callable

from drivers.base import Camera, Frame
from core.bundle import BundleReader
from core.config import RoverConfig
from core.errors import BundleError, CameraError, CameraStallError
from vision.camera_model import CameraModel


class ReplayCamera(Camera):
    def __init__(self, cfg: RoverConfig, clock: Callable[[], int] = time.monotonic_ns):
        self.cfg = cfg
        self._clock = clock
        src = cfg.camera.replay_bundle
        if src is None:
            raise CameraError("replay camera: camera.replay_bundle is not set")
        try:
            self._reader = BundleReader(src)
            self._records = self._reader.frames()
            self._model = CameraModel.load(self._reader.camera_yaml)
        except BundleError as e:
            raise CameraError(f"replay camera: cannot play {src}: {e}") from e
        if not self._records:
            raise CameraError(f"replay camera: {src} has no frames")
        self.width, self.height = self._model.width, self._model.height
        self._exposure = self._read_exposures()
        self._pos = 0
        self._offset_ns: int | None = None
        self.skipped = 0
        self.skipped_files: list[str] = []
        self._closed = False

    def _read_exposures(self) -> dict[int, tuple[float, float]]:
        """Per-index (exposure_us, analogue_gain) from the optional frames.csv columns."""
        out: dict[int, tuple[float, float]] = {}
        cc = self.cfg.camera
        try:
            with (self._reader.path / "frames.csv").open(newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        out[int(row["index"])] = (float(row.get("exposure_us") or cc.exposure_us),
                                                  float(row.get("analogue_gain") or cc.analogue_gain))
                    except (TypeError, ValueError):
                        continue      # the reader above already vetted the required columns
        except OSError as e:
            raise CameraError(f"replay camera: {self._reader.path / 'frames.csv'}: {e}") from e
        return out

    @property
    def frames_total(self) -> int:
        return len(self._records)

    def start(self) -> None:
        if self._closed:
            raise CameraError("replay camera: start after close")
        if self._offset_ns is None:
            self._offset_ns = self._clock() - self._records[0].t_ns

    def camera_model(self) -> CameraModel:
        return self._model

    def capture(self, timeout_s: float) -> Frame:
        if self._offset_ns is None:
            raise CameraError("replay camera: capture before start")
        deadline = self._clock() + int(timeout_s * 1e9)
        while self._pos < len(self._records):
            rec = self._records[self._pos]
            t_ns = rec.t_ns + self._offset_ns
            if self.cfg.camera.replay_realtime:
                wait_ns = t_ns - self._clock()
                if t_ns > deadline:
                    time.sleep(max(deadline - self._clock(), 0) / 1e9)
                    raise CameraStallError(f"replay camera: no frame within {timeout_s:.2f} s")
                if wait_ns > 0:
                    time.sleep(wait_ns / 1e9)
            self._pos += 1
            try:
                image = self._reader.read_image(rec)
            except BundleError:
                image = None
            if image is None or image.shape[:2] != (self.height, self.width):
                self.skipped += 1
                self.skipped_files.append(rec.file)
                continue
            exp, gain = self._exposure.get(rec.index, (self.cfg.camera.exposure_us, self.cfg.camera.analogue_gain))
            return Frame(seq=rec.index, t_ns=int(t_ns), image=image, exposure_us=exp, analogue_gain=gain)
        # end of the recording: behave like a sensor that stopped delivering
        time.sleep(max(deadline - self._clock(), 0) / 1e9)
        raise CameraStallError(f"replay camera: end of recording {self._reader.path} "
                               f"({len(self._records)} frames, {self.skipped} skipped)")

    def close(self) -> None:
        self._closed = True
