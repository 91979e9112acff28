"""Simulated camera: renders the virtual road from the simulated vehicle's true pose.

A frame's ``t_ns`` is the start of its exposure on ``clock``. Frames exist at fixed slots
``t0 + seq / fps`` like a free-running sensor: a caller that is late by more than a frame
gets the newest slot and a ``seq`` gap, as a real camera drops frames nobody read.
With ``pace=False`` (offline rendering on a virtual clock) ``capture`` never sleeps and
returns the next slot, whatever the clock says.

Faults for tests: ``stall(seconds)``, ``drop_next(n)``, ``corrupt_next()``.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from drivers.base import Camera, Frame
from drivers.sim.render import CameraPose, GroundRenderer
from drivers.sim.road import VirtualRoad
from drivers.sim.sensor import NOMINAL_EXPOSURE, SensorNoise, ShadowField, Vibration
from drivers.sim.truth import TruthWriter
from drivers.sim.vehicle import SimVehicle
from core.config import RoverConfig
from core.errors import CameraError, CameraStallError
from vision.camera_model import CameraModel


@dataclass(frozen=True)
class DeliveredFrame:
    seq: int
    t_ns: int                   # exposure start
    delivered_ns: int           # clock when capture() returned it
    pose: CameraPose            # true camera pose at exposure start
    corrupt: bool


def sim_camera_model(cfg: RoverConfig) -> CameraModel:
    """The simulated camera's model: ``sim.camera.model`` if given, else the built-in one."""
    sc, cc = cfg.sim.camera, cfg.camera
    if sc.model is not None:
        m = CameraModel.load(sc.model)
        return m if (m.width, m.height) == (cc.width, cc.height) else m.scaled(cc.width, cc.height)
    return CameraModel.default(cc.width, cc.height, sc.hfov_deg, sc.tilt_deg, sc.height_m)


class SimCamera(Camera):
    HISTORY = 2000

    def __init__(self, cfg: RoverConfig, vehicle: SimVehicle, clock: Callable[[], int] = time.monotonic_ns,
                 pace: bool = True, road: VirtualRoad | None = None, conditions=None):
        """``conditions``: a :class:`drivers.sim.conditions.Conditions` (exposure steps, surface effects)."""
        self.cfg = cfg
        self.vehicle = vehicle
        self._clock = clock
        self._pace = pace
        self._model = sim_camera_model(cfg)
        self.width, self.height = self._model.width, self._model.height
        self.road = road or VirtualRoad(cfg.sim.road)
        self._renderer: GroundRenderer | None = None
        seed = cfg.sim.road.seed
        self._vib = Vibration(cfg.sim.camera, seed)
        self._noise: SensorNoise | None = None
        self._shadows = ShadowField(self.road, seed) if cfg.sim.camera.shadows else None
        self._conditions = conditions
        self._surface = None
        if conditions is not None and conditions.has_surface_effects:
            from drivers.sim.conditions import SurfaceEffects
            self._surface = SurfaceEffects(conditions, self.road, seed)
        self._rng = np.random.default_rng([seed, 2024])
        self._period_ns = int(round(1e9 / cfg.camera.fps))
        self._exposure_ns = int(cfg.camera.exposure_us * 1000)
        self._lock = threading.Lock()
        self._t0: int | None = None
        self._next_seq = 0
        self._stall_until_ns = 0
        self._drop = 0
        self._corrupt = 0
        self.history: deque[DeliveredFrame] = deque(maxlen=self.HISTORY)
        self._truth = TruthWriter(cfg.sim.truth_dir, self.road, self._model) if cfg.sim.truth_dir else None
        self._closed = False

    # ---- Camera interface ------------------------------------------------------
    def start(self) -> None:
        if self._closed:
            raise CameraError("sim camera: start after close")
        if self._renderer is None:
            self._renderer = GroundRenderer(self._model, self.road)
            self._vignette3 = cv2.cvtColor(self._renderer.vignette, cv2.COLOR_GRAY2BGR)
            self._noise = SensorNoise(self.cfg.sim.camera.noise_sigma, self.height, self.width, self.cfg.sim.road.seed)
        if self._t0 is None:
            self._t0 = self._clock()

    def camera_model(self) -> CameraModel:
        return self._model

    def capture(self, timeout_s: float) -> Frame:
        if self._renderer is None or self._t0 is None:
            raise CameraError("sim camera: capture before start")
        with self._lock:
            now = self._clock()
            seq = self._next_seq
            t_slot = self._t0 + seq * self._period_ns
            if self._pace and now > t_slot + self._period_ns:
                seq = (now - self._t0) // self._period_ns      # the sensor overwrote unread frames
                t_slot = self._t0 + seq * self._period_ns
            stalled = self._stall_until_ns > t_slot
            if stalled:
                n = -(-(self._stall_until_ns - self._t0) // self._period_ns)
                seq, t_slot = n, self._t0 + n * self._period_ns
            if self._drop:
                seq += self._drop
                t_slot += self._drop * self._period_ns
                self._drop = 0
            if self._pace:
                wait_s = (t_slot + self._exposure_ns - now) / 1e9      # ready when its exposure ends
            else:
                wait_s = (t_slot - now) / 1e9 if stalled else 0.0    # virtual clock: only a stall waits
            stall = wait_s > timeout_s
            if not stall:
                self._next_seq = seq + 1
                corrupt = self._corrupt > 0
                if corrupt:
                    self._corrupt -= 1
        # sleep outside the lock, so faults can be scripted from another thread meanwhile
        if stall:
            if self._pace:
                time.sleep(max(timeout_s, 0.0))
            raise CameraStallError(f"sim camera: no frame within {timeout_s:.2f} s")
        if self._pace and wait_s > 0:
            time.sleep(wait_s)
        image, pose = self._render(seq, t_slot, corrupt)
        delivered = self._clock()
        self.history.append(DeliveredFrame(seq, t_slot, delivered, pose, corrupt))
        cc = self.cfg.camera
        return Frame(seq=seq, t_ns=t_slot, image=image, exposure_us=float(cc.exposure_us), analogue_gain=float(cc.analogue_gain))

    # ---- faults ------------------------------------------------------------------
    def stall(self, seconds: float) -> None:
        """Deliver nothing for ``seconds`` from now (a hung sensor or cable)."""
        with self._lock:
            self._stall_until_ns = self._clock() + int(seconds * 1e9)

    def drop_next(self, n: int = 1) -> None:
        """Skip the next ``n`` frames: the sensor drops them, ``seq`` jumps."""
        with self._lock:
            self._drop += int(n)

    def corrupt_next(self) -> None:
        """The next frame is garbage (a torn transfer)."""
        with self._lock:
            self._corrupt += 1

    # ---- rendering ---------------------------------------------------------------
    def true_pose(self, t_ns: int) -> tuple[CameraPose, float, float]:
        """True camera pose at ``t_ns``, plus the vehicle's true speed and travelled distance."""
        st = self.vehicle.state_at(t_ns)
        t_s = (t_ns - (self._t0 or 0)) / 1e9
        pose = CameraPose(st.x_m, st.y_m, self._model.height_m + self._vib.height_m(t_s), st.heading_rad,
                          self._model.tilt_deg + self._vib.pitch_deg(t_s))
        return pose, st.speed_mps, st.distance_m

    def _render(self, seq: int, t_ns: int, corrupt: bool) -> tuple[np.ndarray, CameraPose]:
        pose, speed, dist = self.true_pose(t_ns)
        cc, sc = self.cfg.camera, self.cfg.sim.camera
        if corrupt:
            img = self._rng.integers(0, 256, (self.height, self.width, 3), dtype=np.uint8)
            img[self._rng.integers(0, self.height // 2):] = 0          # a torn tail, like a cut transfer
        else:
            optical = self._renderer.render(pose, speed, cc.exposure_us * 1e-6, sc.motion_blur)
            if self._surface is not None:
                optical = self._surface.apply(optical, self._renderer.last_map, self._renderer.current_window)
            t_s = (t_ns - self._t0) / 1e9
            g = self._vib.exposure_gain(t_s) * cc.exposure_us * cc.analogue_gain / NOMINAL_EXPOSURE
            if self._conditions is not None:
                g *= self._conditions.exposure_factor(dist)
            if self._shadows is None:
                lit = cv2.multiply(optical, self._vignette3, scale=g, dtype=cv2.CV_32F)
            else:
                wnd = self._renderer.current_window
                light = self._renderer.vignette * self._shadows.sample(wnd.k0, wnd.k1, self._renderer.last_map, wnd.row0)
                lit = cv2.multiply(optical, cv2.cvtColor(light, cv2.COLOR_GRAY2BGR), scale=g, dtype=cv2.CV_32F)
            img = self._noise.apply(lit)
        if self._truth is not None:
            self._truth.frame(seq, t_ns, pose, speed, dist)
        return img, pose

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._renderer is not None:
                self._renderer.close()
        finally:
            if self._truth is not None:
                self._truth.close()
