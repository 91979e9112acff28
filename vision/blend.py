"""Blend: paint each new bird's-eye frame into the strip at the stitching frontier (step 5).

Only the part of a frame beyond (or just behind) the current map boundary is painted. Inside
the old map the new frame's weight is ``alpha = exp(-d^2 / (2 sigma^2))`` with ``d`` the
distance (px) to the map boundary: the new frame takes over smoothly at the frontier and
never repaints settled strip. Optionally the overlap is blended band by band in a Laplacian
pyramid (no visible low-frequency step when exposure changed between frames).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.strip_store import StripStore


@dataclass(frozen=True)
class BlendParams:
    sigma_px: float = 6.0           # width of the alpha ramp at the frontier
    pyramid_levels: int = 0         # 0 = plain alpha blending


@dataclass
class PaintResult:
    bbox: tuple[int, int, int, int] | None   # strip region touched (u0, v0, u1, v1)
    overlap_px: int                           # pixels seen by both old map and new frame in the ramp
    seam_residual: float                      # mean |gray difference| there (0-255), NaN if no overlap


def _bbox_of(M: np.ndarray, w: int, h: int) -> tuple[float, float, float, float]:
    pts = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], dtype=np.float64) @ M.T
    pts = pts[:, :2] / pts[:, 2:3]
    return pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()


def pyramid_blend(new: np.ndarray, old: np.ndarray, alpha: np.ndarray, levels: int) -> np.ndarray:
    """Blend two float32 images with weight ``alpha`` (HxW) band by band."""
    gn, go, ga = [new], [old], [alpha]
    for _ in range(levels):
        gn.append(cv2.pyrDown(gn[-1]))
        go.append(cv2.pyrDown(go[-1]))
        ga.append(cv2.pyrDown(ga[-1]))
    out = None
    for k in range(levels, -1, -1):
        if k == levels:
            ln, lo = gn[k], go[k]
        else:
            size = (gn[k].shape[1], gn[k].shape[0])
            ln = gn[k] - cv2.pyrUp(gn[k + 1], dstsize=size)
            lo = go[k] - cv2.pyrUp(go[k + 1], dstsize=size)
        a = ga[k][..., None]
        band = a * ln + (1 - a) * lo
        out = band if out is None else cv2.pyrUp(out, dstsize=(band.shape[1], band.shape[0])) + band
    return out


class FrontierBlender:
    def __init__(self, store: StripStore, params: BlendParams = BlendParams()):
        self.store = store
        self.params = params

    def paint(self, bev: np.ndarray, placement: np.ndarray, cols: tuple[int, int],
              u_min: float | None = None) -> PaintResult:
        """Paint BEV columns ``cols`` (c0, c1) placed by ``placement`` (BEV px -> strip px)."""
        c0, c1 = int(cols[0]), int(cols[1])
        window = bev[:, c0:c1]
        h, w = window.shape[:2]
        M = placement @ np.array([[1.0, 0, c0], [0, 1.0, 0], [0, 0, 1.0]])
        ua, va, ub, vb = _bbox_of(M, w, h)
        if u_min is not None:
            ua = max(ua, u_min)
        u0, v0, u1, v1 = int(np.floor(ua)) - 1, int(np.floor(va)) - 1, int(np.ceil(ub)) + 2, int(np.ceil(vb)) + 2
        if u1 - u0 < 2 or v1 - v0 < 2:
            return PaintResult(None, 0, float("nan"))
        shift = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ M
        size = (u1 - u0, v1 - v0)
        new = cv2.warpPerspective(window, shift, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        inside = cv2.warpPerspective(np.full((h, w), 255, np.uint8), shift, size, flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        old, covered = self.store.read_region(u0, v0, u1, v1)
        if covered.any():
            # a window covered to its border has no zero pixel: the transform then reads ~1e38, whose square overflows
            d = np.minimum(cv2.distanceTransform(covered.astype(np.uint8), cv2.DIST_L2, 3), 1e4)
            alpha = np.where(covered, np.exp(-(d * d) / (2 * self.params.sigma_px ** 2)), 1.0).astype(np.float32)
        else:
            alpha = np.ones(covered.shape, np.float32)
        paint = inside & (alpha > 0.01)
        if not paint.any():
            return PaintResult(None, 0, float("nan"))
        ramp = paint & covered & (alpha < 0.99)
        if ramp.any():
            d = (cv2.cvtColor(new, cv2.COLOR_BGR2GRAY).astype(np.int16)
                 - cv2.cvtColor(old, cv2.COLOR_BGR2GRAY).astype(np.int16))[ramp]
            # an exposure change shifts the whole ramp: only what differs beyond that counts
            residual = float(np.abs(d - np.median(d)).mean())
        else:
            residual = float("nan")
        a = np.where(paint, alpha, 0.0).astype(np.float32)
        old_f = np.where(covered[..., None], old, new).astype(np.float32)
        new_f = new.astype(np.float32)
        if self.params.pyramid_levels > 0:
            out = pyramid_blend(new_f, old_f, a, self.params.pyramid_levels)
        else:
            out = old_f + a[..., None] * (new_f - old_f)
        out = np.clip(out, 0, 255).astype(np.uint8)
        self.store.write_region(u0, v0, out, paint)
        return PaintResult((u0, v0, u1, v1), int(ramp.sum()), residual)
