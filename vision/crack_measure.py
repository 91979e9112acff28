"""The one definition of a crack's length and of a speck, for the rover and the backend.

Length (pixels): the sum of the one-pixel skeleton's links, weighted by the local
orientation (:func:`vision.metrics.length_weights`), plus the distance-transform radius at
each end point (thinning eats half a width at each end; an isolated dot counts it twice).
It is a sum over skeleton pixels, so a crack seen tile by tile measures the same.

A crack joined across gaps (the survey's rule: pieces within 25 mm are one crack) runs on
through them: its length also carries each gap it is joined across, from a piece's skeleton end
on in the direction it ends in to the nearest pixel of the next piece, less the end radius
already counted (:func:`bridged_gap_lengths`: the shortest gaps that join the pieces, a minimum
spanning tree; each gap carried by the end it starts from; a dot has no direction and carries none). On the simulated survey the rover's masks break a
crack into pieces 8 px apart on average: 3.9 m of the 30 m road's 123 m (bench/RESULTS.md, Survey). The rover's
detections (vision.detect_worker), the metrics (vision.metrics) and the backend's
tile-by-tile crack index (vision.hfr.crack_index, which sums :func:`skeleton_pixel_lengths`
per pixel as tiles arrive) all measure with it.

Speck: a short crack the detector is unsure of: shorter than ``SPECK_MM`` *and* less
confident than ``SPECK_CONFIDENCE``. Such instances are mostly road texture (bench/RESULTS.md,
HFR); they are still listed, flagged, never silently dropped.
"""
from __future__ import annotations

import cv2
import numpy as np

from vision import metrics as M

SPECK_MM = 80.0
SPECK_CONFIDENCE = 0.6


def skeleton_pixel_lengths(weights: np.ndarray, dist: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Length carried by each skeleton pixel: its orientation weight, plus the radius at an
    end point (twice for an isolated pixel). Arrays of equal shape, one entry per pixel."""
    ends = neighbours <= 1
    return weights + np.where(ends, dist, 0) * np.where(neighbours == 0, 2, 1)


def crack_length_px(mask: np.ndarray, skel: np.ndarray | None = None, dist: np.ndarray | None = None) -> float:
    """Length of a crack mask in pixels (see the module doc); 0 for an empty mask."""
    m = M.as_bool(mask)
    skel = M.skeletonize(m) if skel is None else skel
    if not skel.any():
        return 0.0
    dist = M.distance_map(m) if dist is None else dist
    ys, xs = np.nonzero(skel)
    per_px = skeleton_pixel_lengths(M.length_weights(skel)[ys, xs], dist[ys, xs], M.neighbour_count(skel)[ys, xs])
    return float(per_px.sum())


def bridged_gap_lengths(mask: np.ndarray, skel: np.ndarray, dist: np.ndarray, gap_px: float,
                        reach_px: int = 8, cone_cos: float = 0.7) -> np.ndarray:
    """Gap length carried by each skeleton end of ``mask`` (0 elsewhere): the gaps of at most
    ``gap_px`` that join its 8-connected pieces, shortest first while they join new pieces (a
    minimum spanning tree over the pieces). A gap runs on from an end: from its skeleton pixel,
    within 45 degrees (``cone_cos``) of the direction the piece ends in (its skeleton within
    ``reach_px``), to the nearest pixel of another piece there, less the end's radius ``dist``
    (already part of the piece's length). A dot has no direction: grains of texture a few
    millimetres apart join one crack under the rule but do not make it longer."""
    out = np.zeros(mask.shape, np.float64)
    if gap_px <= 0:
        return out
    n, raw = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return out
    s = skel.astype(bool)
    ey, ex = np.nonzero(s & (M.neighbour_count(s) == 1))
    R = int(np.ceil(gap_px))
    edges = []
    for y, x in zip(ey.tolist(), ex.tolist()):
        a = raw[y, x]
        sy, sx = np.nonzero(s[max(0, y - reach_px):y + reach_px + 1, max(0, x - reach_px):x + reach_px + 1]
                            & (raw[max(0, y - reach_px):y + reach_px + 1, max(0, x - reach_px):x + reach_px + 1] == a))
        dy, dx = y - (sy.mean() + max(0, y - reach_px)), x - (sx.mean() + max(0, x - reach_px))
        norm = float(np.hypot(dy, dx))
        if norm < 1e-6:
            continue
        y0, x0 = max(0, y - R), max(0, x - R)
        win = raw[y0:y + R + 1, x0:x + R + 1]
        oy, ox = np.nonzero((win > 0) & (win != a))
        if oy.size == 0:
            continue
        vy, vx = oy + y0 - y, ox + x0 - x
        d = np.hypot(vy, vx)
        ahead = (vy * dy + vx * dx) >= cone_cos * d * norm
        if not ahead.any():
            continue
        d = np.where(ahead, d, np.inf)
        k = int(np.argmin(d))
        if d[k] <= gap_px:
            edges.append((float(d[k]), y, x, int(a), int(win[oy[k], ox[k]])))
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for d, y, x, a, b in sorted(edges):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            out[y, x] += max(d - float(dist[y, x]), 0.0)
    return out


def is_speck(length_mm: float, confidence: float, speck_mm: float = SPECK_MM,
             speck_confidence: float = SPECK_CONFIDENCE) -> bool:
    """A short crack the detector is unsure of (see the module doc)."""
    return length_mm < speck_mm and confidence < speck_confidence
