"""The strip's no-data pixels, as a detector must see them.

A strip (or a stretch of it) is painted only where frames landed; elsewhere it is black and
``valid`` is False. Black next to road is a dark edge, which any crack detector reads as a
crack, and even road-coloured fill leaves a seam where the texture stops. So detectors are
given the no-data pixels filled with plain road colour (:func:`fill_no_data`), and nothing is
reported within a few millimetres of the edge (:func:`inner`). On a 20 m simulated run 16 % of
the detected and of the refined crack pixels lay within 6 px of that edge before this.
"""
from __future__ import annotations

import cv2
import numpy as np


def fill_no_data(bgr: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``bgr`` with its no-data pixels set to the median colour of its valid ones (a copy
    when anything changes; the input itself when all or nothing is valid)."""
    if not valid.any() or valid.all():
        return bgr
    # a 4x4 grid of the valid pixels is plenty for a fill colour (the full median cost 35 ms a stretch)
    sample = bgr[::4, ::4][valid[::4, ::4]]
    if not len(sample):
        sample = bgr[valid]
    out = bgr.copy()
    out[~valid] = np.median(sample, axis=0).astype(bgr.dtype)
    return out


def inner(valid: np.ndarray, edge_px: float) -> np.ndarray:
    """``valid`` less a band ``edge_px`` wide along its no-data edge (the array's own border is
    not an edge: a window of a larger strip goes on beyond it)."""
    r = int(round(edge_px))
    if r <= 0 or valid.all():
        return valid
    k = 2 * r + 1
    return cv2.erode(valid.astype(np.uint8), np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=1) > 0
