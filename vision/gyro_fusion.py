"""Fuse: a gyro's rotation between the frames of every link, as a prior for the windowed adjustment.

Not the gyro's absolute heading: its bias (1-2e-4 rad/s in the simulator, walking) makes that drift
by tens of mrad. The bias is estimated as the slope of gyro - chain heading over the last
GYRO_BIAS_WINDOW_S of frames the adjustment has let go, and no prior is used before
GYRO_MIN_HISTORY_S of them (issue 12, bench/RESULTS.md, Stitching).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

GYRO_BIAS_WINDOW_S = 80.0
GYRO_MIN_HISTORY_S = 10.0


def gyro_bias(hist) -> float | None:
    """Rate (rad/s) of gyro minus chain heading over ``hist`` [(t_s, gyro, chain), ...], or None
    when it spans less than GYRO_MIN_HISTORY_S."""
    if len(hist) < 3 or hist[-1][0] - hist[0][0] < GYRO_MIN_HISTORY_S:
        return None
    a = np.asarray(hist, dtype=np.float64)
    return float(np.polyfit(a[:, 0] - a[0, 0], a[:, 1] - a[:, 2], 1)[0])


class GyroFusion:
    """The gyro's heading beside the chain's: read on every frame, recorded for frames the adjustment
    holds from now on, turned into rotation priors for the links of an adjustment window.

    ``sigma_rad``: white noise of one reading; ``sign``: the strip's rotation sense against the
    heading's; ``point_sigma_px``: the keypoint noise the adjustment's rows are scaled by."""

    def __init__(self, sigma_rad: float, sign: float, point_sigma_px: float):
        self.sigma_rad, self.sign, self.point_sigma_px = sigma_rad, sign, point_sigma_px
        self.now_rad = 0.0                       # unwrapped, in the strip's rotation sense
        self._raw: float | None = None           # last heading read (wrapped)
        self._hist: deque = deque()              # (t_s, gyro, chain heading) of frames let go
        self._chain_last: float | None = None

    def read(self, heading_rad: float) -> float:
        """One frame's heading (wrapped, as the sensor gives it); returns the unwrapped gyro heading."""
        step = 0.0 if self._raw is None else (heading_rad - self._raw + math.pi) % (2 * math.pi) - math.pi
        self._raw = heading_rad
        self.now_rad += self.sign * step
        return self.now_rad

    def priors(self, frames, links) -> list | None:
        """Every link's rotation as the gyro saw it (bias removed): (i, j, rotation, weight) for the
        adjustment; None while the bias is unknown. ``frames`` carry ``gyro_rad`` and ``t_s``."""
        bias = gyro_bias(self._hist)
        if bias is None:
            return None
        wt = self.point_sigma_px / (math.sqrt(2.0) * self.sigma_rad)    # a difference of two readings
        out = []
        for lk in links:
            a, b = frames[lk.i], frames[lk.j]
            if a.gyro_rad is not None and b.gyro_rad is not None:
                out.append((lk.i, lk.j, (a.gyro_rad - b.gyro_rad) - bias * (a.t_s - b.t_s), wt))
        return out or None

    def record(self, t_s: float, gyro_rad: float | None, pose: np.ndarray) -> None:
        """A frame the adjustment holds from now on: its gyro and chain heading (from its placement
        ``pose``) go into the bias estimate."""
        if gyro_rad is None or (self._hist and t_s <= self._hist[-1][0]):
            return
        th = math.atan2(pose[1, 0], pose[0, 0])
        if self._chain_last is not None:
            th = self._chain_last + (th - self._chain_last + math.pi) % (2 * math.pi) - math.pi
        self._chain_last = th
        self._hist.append((t_s, gyro_rad, th))
        while self._hist and self._hist[-1][0] - self._hist[0][0] > GYRO_BIAS_WINDOW_S:
            self._hist.popleft()
