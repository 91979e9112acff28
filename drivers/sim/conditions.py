"""Capture conditions the simulator can render on top of the default drive (issue 12).

A :class:`Conditions` names one row of the stitching conditions table: frame rate, speed
with stops, tree shadows, auto-exposure steps, low-texture surface stretches, dark wet
patches, a gentle lane change and a vibration factor. Everything stays a deterministic
function of the seed and the true distance, so a row renders the same every time.

The surface effects are world-fixed (they move with the road, like the real thing) and
applied to the optical image before lighting: :class:`SurfaceEffects` reads the world
position of every pixel from the renderer's sampling map.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.sim.road import VirtualRoad
from drivers.sim.sensor import ShadowField
from core.config import RoverConfig
from core.errors import ConfigError

LOW_TEXTURE_CONTRAST = 0.2      # share of the texture's contrast left on a fresh, smooth surface
LOW_TEXTURE_RAMP_M = 0.15       # soft edges of a low-texture stretch
WET_DARKEN = 0.5                # light lost on a wet patch (wet asphalt is much darker)
WET_CONTRAST = 0.6              # and the water film smooths the fine texture


@dataclass(frozen=True)
class Conditions:
    name: str = "default"
    fps: float = 10.0
    speed_mps: float = 0.5
    stops: tuple[tuple[float, float], ...] = ()            # (true distance m where braking starts, seconds standing)
    shadows: bool = False
    exposure_steps: tuple[tuple[float, float], ...] = ()   # (true distance m, brightness factor from there)
    low_texture: tuple[tuple[float, float], ...] = ()      # (x0 m, x1 m) stretches of smooth surface
    wet_patches: bool = False
    lane_change: tuple[float, float, float] | None = None  # (start m, length m, lateral offset m)
    vibration_scale: float = 1.0

    def validate(self) -> None:
        if not (0.5 <= self.fps <= 120) or not (0.05 <= self.speed_mps <= 3.0):
            raise ConfigError(f"conditions {self.name!r}: fps {self.fps} or speed {self.speed_mps} m/s out of range")
        if any(s < 0 or d <= 0 for s, d in self.stops):
            raise ConfigError(f"conditions {self.name!r}: a stop needs distance >= 0 and a positive duration")
        if any(g <= 0 for _, g in self.exposure_steps):
            raise ConfigError(f"conditions {self.name!r}: exposure step factors must be positive")
        if self.vibration_scale < 0:
            raise ConfigError(f"conditions {self.name!r}: vibration_scale must be >= 0")

    def apply_to(self, cfg: RoverConfig) -> RoverConfig:
        """A copy of ``cfg`` with this row's frame rate, shadows and vibration."""
        self.validate()
        sc = cfg.sim.camera
        cam = dataclasses.replace(sc, shadows=self.shadows or sc.shadows,
                                  vibration_pitch_deg=sc.vibration_pitch_deg * self.vibration_scale,
                                  vibration_height_mm=sc.vibration_height_mm * self.vibration_scale)
        return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, fps=self.fps),
                                   sim=dataclasses.replace(cfg.sim, camera=cam))

    def exposure_factor(self, distance_m: float) -> float:
        f = 1.0
        for at, g in self.exposure_steps:
            if distance_m >= at:
                f = g                     # each step sets the new level (an auto-exposure jump)
        return f

    @property
    def has_surface_effects(self) -> bool:
        return bool(self.low_texture) or self.wet_patches


# The rows of `bench.bench_stitch --conditions`; distances scale with the row length.
def table(length_m: float) -> list[Conditions]:
    L = float(length_m)
    stops = ((0.3 * L, 2.0), (0.7 * L, 1.0))
    return [
        Conditions("fps4", fps=4.0),
        Conditions("fps6", fps=6.0),
        Conditions("fps10", fps=10.0),
        Conditions("fps15", fps=15.0),
        Conditions("slow0.2_stops", fps=10.0, speed_mps=0.2, stops=stops),
        Conditions("fast1.0_stops", fps=10.0, speed_mps=1.0, stops=stops),
        Conditions("shadows", fps=6.0, shadows=True),
        Conditions("exposure_steps", exposure_steps=((0.2 * L, 0.6), (0.45 * L, 1.35), (0.7 * L, 0.8))),
        Conditions("low_texture", low_texture=((0.2 * L, 0.2 * L + 1.5), (0.6 * L, 0.6 * L + 2.0))),
        Conditions("wet_patches", wet_patches=True),
        Conditions("lane_change", lane_change=(0.25 * L, min(8.0, 0.5 * L), 0.8)),
        Conditions("vibration_x2", vibration_scale=2.0),
    ]


def lane_change_heading(s: np.ndarray, lane_change: tuple[float, float, float] | None) -> np.ndarray:
    """Heading (rad) of a smooth lateral offset y(s) = A * smoothstep((s - s0) / L)."""
    s = np.asarray(s, dtype=np.float64)
    if lane_change is None:
        return np.zeros_like(s)
    s0, length, offset = lane_change
    if length <= 0:
        raise ConfigError("lane change: length must be positive")
    u = np.clip((s - s0) / length, 0.0, 1.0)
    dy_ds = offset / length * 6.0 * u * (1.0 - u)     # derivative of 3u^2 - 2u^3
    return np.arctan(dy_ds)


class WetField(ShadowField):
    """World-fixed dark wet patches: a few large soft blobs per section, sampled like shadows."""

    depth = WET_DARKEN
    penumbra_px = 3.0

    def _blobs(self, k: int) -> list[tuple[float, float, float]]:
        if k < 0:
            return []
        rng = np.random.default_rng([self.seed, k, 4242])
        if rng.random() < 0.5:
            return []
        sec_m = self.sec_cols * self.r_m
        cx = self.road.x_start_m + (k + rng.random()) * sec_m
        cy = rng.uniform(-0.6, 0.6)
        n = int(rng.integers(3, 8))
        xs = cx + rng.normal(0, 0.15, n)
        ys = cy + rng.normal(0, 0.15, n)
        rs = rng.uniform(0.06, 0.2, n)
        return list(zip(xs, ys, rs))


class SurfaceEffects:
    """Low-texture stretches and wet patches applied to the renderer's optical image."""

    def __init__(self, cond: Conditions, road: VirtualRoad, seed: int):
        self.cond = cond
        self.road = road
        self.wet = WetField(road, seed) if cond.wet_patches else None

    def _contrast(self, x_m: np.ndarray) -> np.ndarray:
        c = np.ones_like(x_m, dtype=np.float32)
        for x0, x1 in self.cond.low_texture:
            # 1 outside, LOW_TEXTURE_CONTRAST inside, linear ramps at the ends
            inside = np.clip(np.minimum(x_m - x0, x1 - x_m) / LOW_TEXTURE_RAMP_M + 0.5, 0.0, 1.0)
            c = np.minimum(c, 1.0 - (1.0 - LOW_TEXTURE_CONTRAST) * inside.astype(np.float32))
        return c

    def apply(self, optical: np.ndarray, tex_map: np.ndarray, window) -> np.ndarray:
        """``optical`` uint8 BGR; ``tex_map`` (H, W, 2) texture px of ``window`` (the renderer's)."""
        if not self.cond.has_surface_effects:
            return optical
        img = optical.astype(np.float32)
        mean = cv2.blur(img, (31, 31))
        gain = np.ones(img.shape[:2], np.float32)
        contrast = np.ones(img.shape[:2], np.float32)
        if self.cond.low_texture:
            x_m = self.road.x_start_m + (tex_map[..., 0] + window.col0 + 0.5) * self.road.r_m
            contrast *= self._contrast(x_m)
        if self.wet is not None:
            light = self.wet.sample(window.k0, window.k1, tex_map.copy(), window.row0)
            wet = (1.0 - light) / WET_DARKEN                   # 0 dry .. 1 wet
            gain *= light
            contrast *= 1.0 - (1.0 - WET_CONTRAST) * wet
        out = (mean + (img - mean) * contrast[..., None]) * gain[..., None]
        return np.clip(out, 0, 255).astype(np.uint8)


def stop_schedule(cond: Conditions, accel_mps2: float):
    """A function (true distance m, t_ns) -> commanded speed, standing still at each stop."""
    brake_s = cond.speed_mps / accel_mps2
    pending = sorted(cond.stops)
    state = {"until_ns": None, "next": 0}

    def command(distance_m: float, t_ns: int) -> float:
        if state["until_ns"] is not None:
            if t_ns < state["until_ns"]:
                return 0.0
            state["until_ns"] = None
            state["next"] += 1
        k = state["next"]
        if k < len(pending) and distance_m >= pending[k][0]:
            # braking takes speed / accel; the stand time counts from standing still
            state["until_ns"] = t_ns + int((brake_s + pending[k][1]) * 1e9)
            return 0.0
        return cond.speed_mps

    return command
