"""What happens between the optics and the pixels of the simulated camera.

Mount vibration (pitch and height), slow exposure drift (clouds, the auto-nothing of a fixed
exposure under changing light), world-fixed mottled tree shadows and sensor noise. All are
deterministic functions of the seed and the frame time, so a run can be reproduced.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from drivers.sim.road import VirtualRoad
from core.config import SimCameraConfig

SHADOW_MM = 10.0                # resolution of the shadow field
SHADOW_DEPTH = 0.55             # light lost in a shadow
NOMINAL_EXPOSURE = 2000.0 * 2.0  # exposure_us x gain at which the texture is rendered as is


class Vibration:
    """Pitch and height disturbance of the camera mount, sums of incommensurate sines."""

    def __init__(self, cfg: SimCameraConfig, seed: int):
        rng = np.random.default_rng([seed, 5150])
        self.pitch_amp = cfg.vibration_pitch_deg
        self.height_amp = cfg.vibration_height_mm / 1000.0
        self._ph = rng.uniform(0, 2 * math.pi, 6)
        self._drift_ph = rng.uniform(0, 2 * math.pi, 2)
        self.drift_amp = cfg.exposure_drift

    def pitch_deg(self, t_s: float) -> float:
        p = self._ph
        return self.pitch_amp * (0.6 * math.sin(2 * math.pi * 4.3 * t_s + p[0])
                                 + 0.3 * math.sin(2 * math.pi * 7.9 * t_s + p[1])
                                 + 0.1 * math.sin(2 * math.pi * 1.1 * t_s + p[2]))

    def height_m(self, t_s: float) -> float:
        p = self._ph
        return self.height_amp * (0.7 * math.sin(2 * math.pi * 5.1 * t_s + p[3])
                                  + 0.3 * math.sin(2 * math.pi * 11.3 * t_s + p[4]))

    def exposure_gain(self, t_s: float) -> float:
        """Relative scene brightness: slow drift of the light."""
        p = self._drift_ph
        return 1.0 + self.drift_amp * (0.6 * math.sin(2 * math.pi * t_s / 11.0 + p[0])
                                       + 0.4 * math.sin(2 * math.pi * t_s / 3.7 + p[1]))


class ShadowField:
    """World-fixed light factor (1 = sun, 1 - SHADOW_DEPTH = shade) of trees beside the road."""

    depth = SHADOW_DEPTH
    penumbra_px = 0.8           # about a centimetre

    def __init__(self, road: VirtualRoad, seed: int):
        self.road = road
        self.seed = seed
        self.r_m = SHADOW_MM / 1000.0
        self.sec_cols = int(round(road.section_cols * road.r_m / self.r_m))
        self.rows = int(round(road.width_m / self.r_m))
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def _blobs(self, k: int) -> list[tuple[float, float, float]]:
        if k < 0:
            return []
        rng = np.random.default_rng([self.seed, k, 777])
        if rng.random() < 0.45:               # stretches without trees
            return []
        sec_m = self.sec_cols * self.r_m
        cx = self.road.x_start_m + (k + rng.random()) * sec_m
        cy = rng.uniform(-self.road.width_m / 2, self.road.width_m / 2)
        # a crown: many small leaf clusters around a few branches, sun flecks between them
        n_branch = int(rng.integers(3, 7))
        bx = cx + rng.normal(0, 0.3, n_branch)
        by = cy + rng.normal(0, 0.4, n_branch)
        n = int(rng.integers(150, 300))
        pick = rng.integers(0, n_branch, n)
        xs = bx[pick] + rng.normal(0, 0.12, n)
        ys = by[pick] + rng.normal(0, 0.12, n)
        rs = rng.uniform(0.012, 0.045, n)
        return list(zip(xs, ys, rs))

    def window(self, k0: int, k1: int) -> np.ndarray:
        key = (k0, k1)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        cols = (k1 - k0 + 1) * self.sec_cols
        field = np.zeros((self.rows, cols), np.float32)
        x0 = self.road.x_start_m + k0 * self.sec_cols * self.r_m
        for k in range(k0 - 1, k1 + 2):      # blobs spill over section borders
            for bx, by, br in self._blobs(k):
                u = (bx - x0) / self.r_m
                v = (self.road.width_m / 2 - by) / self.r_m
                rad = br / self.r_m
                cv2.circle(field, (int(round(u)), int(round(v))), max(1, int(round(rad))), 1.0, -1, cv2.LINE_AA)
        field = cv2.GaussianBlur(field, (0, 0), self.penumbra_px)
        light = (1.0 - self.depth * np.clip(field, 0, 1)).astype(np.float32)
        self._cache = {key: light}              # one window at a time: bounded memory
        return light

    def sample(self, k0: int, k1: int, tex_map: np.ndarray, row0: int = 0) -> np.ndarray:
        """Light factor (H, W) for a texture sampling map of a window (sections k0.., rows row0..)."""
        scale = self.road.r_m / self.r_m
        m = tex_map * scale + (0.5 * scale - 0.5)
        if row0:
            m[..., 1] += row0 * scale
        return cv2.remap(self.window(k0, k1), m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class SensorNoise:
    """Gaussian read noise drawn from a bank of pre-generated fields at random offsets."""

    PAD = 61

    def __init__(self, sigma_dn: float, height: int, width: int, seed: int, banks: int = 3):
        self.sigma = sigma_dn
        self._rng = np.random.default_rng([seed, 31337])
        self._h, self._w = height, width
        self._banks = []
        if sigma_dn > 0:
            for _ in range(banks):
                f = self._rng.normal(0.0, sigma_dn, (height + self.PAD, width + self.PAD, 3))
                self._banks.append(np.round(f).astype(np.int16))

    def apply(self, img_f32: np.ndarray) -> np.ndarray:
        """Add noise to a float32 image and saturate to uint8."""
        if not self._banks:
            return cv2.convertScaleAbs(np.maximum(img_f32, 0))
        b = self._banks[int(self._rng.integers(len(self._banks)))]
        dy, dx = (int(v) for v in self._rng.integers(0, self.PAD, 2))
        noise = b[dy:dy + self._h, dx:dx + self._w]
        return cv2.add(img_f32, noise, dtype=cv2.CV_8U)
