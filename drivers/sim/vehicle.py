"""True kinematics of the simulated vehicle (the ground truth odometry is measured against).

The sim motor controller commands it; the sim camera asks where it is at a frame's
timestamp. Thread-safe. The path is a deterministic function of the travelled
distance ``s``: a slow heading wander makes it deviate slightly from a straight line,
as a real vehicle does when told to drive straight.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.config import SimMotorConfig


@dataclass(frozen=True)
class TrueState:
    t_ns: int
    x_m: float            # ground point below the camera, run/world frame
    y_m: float
    heading_rad: float
    speed_mps: float      # true speed along the path
    distance_m: float     # true path length travelled


class SimVehicle:
    STEP_M = 0.005        # path tabulation step

    def __init__(self, cfg: SimMotorConfig | None = None, seed: int = 7,
                 clock: Callable[[], int] = time.monotonic_ns, max_length_m: float = 10000.0,
                 lane_change: tuple[float, float, float] | None = None):
        """``lane_change``: (start m, length m, lateral offset m) of a gentle S-curve, or None."""
        self.cfg = cfg or SimMotorConfig()
        self._lane_change = lane_change
        self._clock = clock
        rng = np.random.default_rng(seed + 1000)
        self._phases = rng.uniform(0, 2 * math.pi, size=3)
        self._wavelengths = (23.0, 9.0, 57.0)
        self._max_len = max_length_m
        self._path_s = np.zeros(1)
        self._path = np.zeros((1, 3))          # x, y, heading at s = k * STEP_M
        self._lock = threading.Lock()
        t0 = clock()
        self._t = t0
        self._speed = 0.0
        self._s = 0.0
        self._target = 0.0
        self._history: deque[tuple[int, float, float]] = deque(maxlen=4000)  # (t_ns, s, speed)
        self._history.append((t0, 0.0, 0.0))

    # ---- path geometry ---------------------------------------------------
    def heading_at(self, s: float | np.ndarray) -> np.ndarray:
        amp = math.radians(self.cfg.heading_wander_deg)
        s = np.asarray(s, dtype=np.float64)
        h = np.zeros_like(s)
        for w, ph, a in zip(self._wavelengths, self._phases, (1.0, 0.35, 0.6)):
            h = h + amp * a * (np.sin(2 * math.pi * s / w + ph) - math.sin(ph))
        if self._lane_change is not None:
            from drivers.sim.conditions import lane_change_heading
            h = h + lane_change_heading(s, self._lane_change)
        return h

    def _extend_path(self, s: float) -> None:
        if s <= self._path_s[-1]:
            return
        n_old = len(self._path_s)
        n_new = int(math.ceil(min(max(s * 1.5, s + 5.0), self._max_len + 50) / self.STEP_M)) + 1
        s_all = np.arange(n_new) * self.STEP_M
        h = self.heading_at(s_all)
        # trapezoid integration of (cos h, sin h) ds
        dx = np.cos(h)
        dy = np.sin(h)
        x = np.concatenate([[0.0], np.cumsum((dx[1:] + dx[:-1]) * 0.5 * self.STEP_M)])
        y = np.concatenate([[0.0], np.cumsum((dy[1:] + dy[:-1]) * 0.5 * self.STEP_M)])
        self._path_s = s_all
        self._path = np.stack([x, y, h], axis=1)
        del n_old

    def pose_at_distance(self, s: float) -> tuple[float, float, float]:
        """(x_m, y_m, heading_rad) after travelling ``s`` metres along the true path."""
        with self._lock:
            self._extend_path(s + self.STEP_M)
            path_s, path = self._path_s, self._path
        i = min(int(s / self.STEP_M), len(path_s) - 2)
        f = (s - path_s[i]) / self.STEP_M
        p = path[i] * (1 - f) + path[i + 1] * f
        return float(p[0]), float(p[1]), float(p[2])

    # ---- dynamics ----------------------------------------------------------
    def command_speed(self, speed_mps: float) -> None:
        with self._lock:
            self._advance(self._clock())
            self._target = float(speed_mps)

    def stop(self) -> None:
        self.command_speed(0.0)

    def _advance(self, t_ns: int) -> None:
        dt = (t_ns - self._t) * 1e-9
        if dt <= 0:
            return
        a = self.cfg.accel_mps2
        v0, vt = self._speed, self._target
        dv = vt - v0
        t_ramp = min(abs(dv) / a, dt) if a > 0 else 0.0
        v1 = v0 + math.copysign(a * t_ramp, dv) if dv else v0
        ds = (v0 + v1) * 0.5 * t_ramp + v1 * (dt - t_ramp)
        self._s += ds
        self._speed = v1
        self._t = t_ns
        self._history.append((t_ns, self._s, self._speed))

    def state_at(self, t_ns: int | None = None) -> TrueState:
        """True state at ``t_ns`` (default now); past times within the last seconds are interpolated."""
        with self._lock:
            now = self._clock()
            self._advance(now)
            if t_ns is None or t_ns >= self._t:
                # extrapolate at constant speed for times slightly in the future
                dt = 0.0 if t_ns is None else (t_ns - self._t) * 1e-9
                s, v, t = self._s + self._speed * dt, self._speed, (now if t_ns is None else t_ns)
            else:
                hist = self._history
                s, v, t = hist[0][1], hist[0][2], t_ns
                prev = hist[0]
                for h in hist:
                    if h[0] >= t_ns:
                        span = h[0] - prev[0]
                        f = (t_ns - prev[0]) / span if span > 0 else 1.0
                        s = prev[1] + f * (h[1] - prev[1])
                        v = prev[2] + f * (h[2] - prev[2])
                        break
                    prev = h
        x, y, hd = self.pose_at_distance(max(s, 0.0))
        return TrueState(int(t), x, y, hd, v, s)
