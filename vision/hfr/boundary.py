"""Stage 5, the crack's edge placed where the image puts it: snap the boundary.

A detector's mask and the watershed's result are right about where a crack is and wrong by a
pixel about where its edges are: too thin on wide cracks (a mask threshold fitted to thin ones),
a pixel too wide on hairlines. Every pixel within ``band_px`` of the mask's boundary, on either
side, is decided again by its own intensity: crack when its membership of the local crack range
(Psi of stage 3a: a logistic step between the window's crack mean and its background) exceeds
``psi_min``. Pixels deeper inside the mask are kept, pixels farther out are never added, so the
step moves an edge, never a crack.

With ``min_half_width_px`` the snap is kept to wide cracks: only band pixels whose part of the
mask is at least that many pixels from edge to centreline are decided again. A hairline's edge is
the blur, not the crack's wall, and re-deciding it by intensity thins or fattens it at random;
a wide crack's wall is a sharp step the intensity places to the pixel (DeepCrack's wide cracks came
out 15 % too thin from a mask threshold fitted to both).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.configschema import opt

_RING = np.ones((3, 3), np.uint8)


@dataclass
class BoundaryParams:
    band_px: int = opt(0, min=0, max=4, help="pixels each side of the mask's edge decided again (0 = off, the calibrated file sets it)")
    psi_min: float = opt(0.3, min=0.0, max=1.0, help="crack-range membership Psi above which a band pixel is crack")
    min_half_width_px: float = opt(0.0, min=0.0, max=20.0,
                                   help="snap only where the mask is at least this half width (px; 0 = everywhere)")


def snap_boundary(mask: np.ndarray, psi: np.ndarray, roi: np.ndarray, params: BoundaryParams) -> np.ndarray:
    """``mask`` with the pixels within ``band_px`` of its edge re-decided by ``psi > psi_min``
    (only inside ``roi``, where the local statistics exist)."""
    if params.band_px <= 0 or not mask.any():
        return mask.copy()
    u8 = mask.astype(np.uint8)
    outer = cv2.dilate(u8, _RING, iterations=params.band_px) > 0
    inner = cv2.erode(u8, _RING, iterations=params.band_px, borderType=cv2.BORDER_REPLICATE) > 0
    band = outer & ~inner
    if params.min_half_width_px > 0:
        band &= wide_parts(mask, params.min_half_width_px, params.band_px)
    return (mask & ~band) | (band & roi & (psi > params.psi_min))


def wide_parts(mask: np.ndarray, min_half_width_px: float, band_px: int) -> np.ndarray:
    """Pixels within ``band_px`` of the edge of the parts of ``mask`` whose half width (distance
    from the edge to the centreline) reaches ``min_half_width_px``: the largest distance-transform
    value within that reach of a pixel is its part's half width, or at least that much."""
    dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    r = int(np.ceil(min_half_width_px)) + band_px
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(dt, disc) >= min_half_width_px
