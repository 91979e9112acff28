"""Synthetic longitudinal cracks of the virtual road: geometry and anti-aliased painting.

A crack is a polyline in the run frame (metres) with a width per vertex. Main cracks run
along the road for many metres with a slow meander plus a small-scale zigzag; branches
leave them at an angle and taper. Painting draws the polylines supersampled into a band
of a texture section, so widths below a pixel still come out with the right coverage.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

VERTEX_STEP_M = 0.008           # polyline vertex spacing
SUPERSAMPLE = 4                 # painting resolution relative to the texture


@dataclass
class Crack:
    xy_m: np.ndarray            # (N, 2) vertices in the run frame
    width_mm: np.ndarray        # (N,) crack width at each vertex
    depth: float                # darkening of the crack core, 0..1
    parent: int                 # index of the main crack a branch leaves, -1 for main cracks

    @property
    def bbox_m(self) -> tuple[float, float, float, float]:
        return (float(self.xy_m[:, 0].min()), float(self.xy_m[:, 0].max()),
                float(self.xy_m[:, 1].min()), float(self.xy_m[:, 1].max()))

    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy_m, axis=0), axis=1).sum())

    def to_dict(self) -> dict:
        return {"parent": self.parent, "depth": round(self.depth, 4), "length_m": round(self.length_m(), 4),
                "xy_m": np.round(self.xy_m, 5).tolist(), "width_mm": np.round(self.width_mm, 4).tolist()}


def _main_crack(rng: np.random.Generator, x_lo: float, x_hi: float, half_width_m: float,
                width_range_mm: tuple[float, float], first: bool) -> Crack:
    span = x_hi - x_lo
    length = float(np.clip(rng.uniform(0.4, 0.9) * span, min(4.0, span), 60.0))
    # the first crack starts right at the beginning, so every short test drive meets one
    x0 = rng.uniform(x_lo, x_lo + 1.0) if first else rng.uniform(x_lo, max(x_lo, x_hi - length))
    # most cracks where a rover driving the middle sees them, some near the edges
    y_lim = min(0.55, 0.8 * half_width_m) if rng.random() < 0.8 else 0.85 * half_width_m
    if first:
        y_lim = min(0.3, 0.6 * half_width_m)
    y0 = rng.uniform(-y_lim, y_lim)
    n = max(2, int(length / VERTEX_STEP_M))
    x = x0 + np.arange(n) * VERTEX_STEP_M
    y = np.full(n, y0)
    for _ in range(3):          # slow meander, wavelengths of metres
        lam = rng.uniform(1.5, 9.0)
        amp = rng.uniform(0.01, 0.06)
        y += amp * np.sin(2 * math.pi * (x - x0) / lam + rng.uniform(0, 2 * math.pi))
    # small-scale zigzag: a mean-reverting random walk of a few millimetres
    jit = np.zeros(n)
    steps = rng.normal(0.0, 0.0009, n)
    for i in range(1, n):
        jit[i] = 0.93 * jit[i - 1] + steps[i]
    y += jit
    y = np.clip(y, -0.95 * half_width_m, 0.95 * half_width_m)
    w0 = rng.uniform(*width_range_mm)
    wvar = 1.0 + 0.3 * np.sin(2 * math.pi * (x - x0) / rng.uniform(0.7, 3.0) + rng.uniform(0, 6.3))
    width = np.clip(w0 * wvar, width_range_mm[0], width_range_mm[1])
    # taper the two ends over 15 cm so a crack starts and ends as a hairline
    ramp = np.clip(np.minimum(np.arange(n), np.arange(n)[::-1]) * VERTEX_STEP_M / 0.15, 0.25, 1.0)
    return Crack(np.stack([x, y], axis=1), width * ramp, float(rng.uniform(0.45, 0.7)), -1)


def _branch(rng: np.random.Generator, main: Crack, parent: int, half_width_m: float) -> Crack:
    n_main = len(main.xy_m)
    i0 = int(rng.integers(n_main // 10, max(n_main // 10 + 1, n_main - n_main // 10)))
    start = main.xy_m[i0]
    side = 1.0 if rng.random() < 0.5 else -1.0
    heading = side * math.radians(rng.uniform(20, 60)) + (0.0 if rng.random() < 0.6 else math.pi)
    length = rng.uniform(0.15, 1.2)
    n = max(2, int(length / VERTEX_STEP_M))
    hd = heading + np.cumsum(rng.normal(0, 0.04, n))
    xy = start + np.cumsum(np.stack([np.cos(hd), np.sin(hd)], axis=1) * VERTEX_STEP_M, axis=0)
    xy[:, 1] = np.clip(xy[:, 1], -0.97 * half_width_m, 0.97 * half_width_m)
    w_start = max(0.5, 0.6 * float(main.width_mm[i0]))
    width = np.linspace(w_start, max(0.4, 0.3 * w_start), n)
    return Crack(np.vstack([start, xy]), np.concatenate([[w_start], width]), main.depth * 0.9, parent)


def generate_cracks(seed: int, count: int, x_lo: float, x_hi: float, width_m: float,
                    width_range_mm: tuple[float, float]) -> list[Crack]:
    """``count`` main cracks with their branches over the road stretch ``[x_lo, x_hi]``."""
    rng = np.random.default_rng([seed, 424242])
    lo, hi = sorted(width_range_mm)
    cracks: list[Crack] = []
    for n in range(count):
        main = _main_crack(rng, x_lo, x_hi, width_m / 2, (lo, hi), first=(n == 0))
        idx = len(cracks)
        cracks.append(main)
        for _ in range(rng.poisson(main.length_m() / 3.0)):
            cracks.append(_branch(rng, main, idx, width_m / 2))
    return cracks


def paint_cracks(cracks: list[Crack], x0_m: float, half_width_m: float, resolution_mm: float,
                 shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coverage, darkening (float32 0..1) and centreline mask (bool) of ``cracks`` on a grid.

    Coverage is the geometric share of each pixel inside a crack; darkening is coverage times
    the crack's core depth.

    The grid has ``shape = (rows, cols)``; pixel (u, v) has its centre at
    x = x0_m + (u + 0.5) r, y = half_width_m - (v + 0.5) r with r = resolution_mm / 1000.
    """
    rows, cols = shape
    r = resolution_mm / 1000.0
    cover = np.zeros(shape, np.float32)
    dark = np.zeros(shape, np.float32)
    centre = np.zeros(shape, np.uint8)
    x1_m = x0_m + cols * r
    S = SUPERSAMPLE
    for c in cracks:
        margin = float(c.width_mm.max()) / 1000.0 + 2 * r
        bx0, bx1, by0, by1 = c.bbox_m
        if bx1 < x0_m - margin or bx0 > x1_m + margin:
            continue
        keep = (c.xy_m[:, 0] >= x0_m - margin) & (c.xy_m[:, 0] <= x1_m + margin)
        idx = np.flatnonzero(keep)
        if idx.size == 0:
            continue
        lo, hi = max(idx[0] - 1, 0), min(idx[-1] + 2, len(c.xy_m))
        xy, w = c.xy_m[lo:hi], c.width_mm[lo:hi]
        u = (xy[:, 0] - x0_m) / r               # continuous pixel coordinates (edges at integers)
        v = (half_width_m - xy[:, 1]) / r
        pad = int(math.ceil(w.max() / resolution_mm)) + 2
        v0 = max(int(math.floor(v.min())) - pad, 0)
        v1 = min(int(math.ceil(v.max())) + pad, rows)
        if v1 <= v0:
            continue
        band = np.zeros(((v1 - v0) * S, cols * S), np.uint8)
        pts = np.stack([u * S, (v - v0) * S], axis=1)
        shift = 4                                # cv2 fixed-point sub-pixel coordinates
        ipts = np.round(pts * (1 << shift)).astype(np.int64)
        thick = np.maximum(1, np.round(w / resolution_mm * S)).astype(int)
        for i in range(len(ipts) - 1):
            cv2.line(band, (int(ipts[i, 0]), int(ipts[i, 1])), (int(ipts[i + 1, 0]), int(ipts[i + 1, 1])),
                     255, int(thick[i]), cv2.LINE_8, shift)
        cov = cv2.resize(band, (cols, v1 - v0), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        np.maximum(cover[v0:v1], cov, out=cover[v0:v1])
        np.maximum(dark[v0:v1], cov * c.depth, out=dark[v0:v1])
        cl = np.round(np.stack([u - 0.5, v - v0 - 0.5], axis=1)).astype(np.int32)
        cv2.polylines(centre[v0:v1], [cl.reshape(-1, 1, 2)], False, 1, 1, cv2.LINE_8)
    return cover, dark, centre.astype(bool)
