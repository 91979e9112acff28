"""Check: whether a bird's-eye frame can be painted and registered at all (before step 4).

A blank or clipped frame, and a frame blurred along the direction of travel, would only add a
wrong link to the chain; the stitcher records them as skipped with the reason given here.
"""
from __future__ import annotations

from collections import deque

import cv2
import numpy as np

BLUR_ANISOTROPY = 0.4          # along/across gradient energy below which a dull frame is motion blur
BLUR_SHARPNESS = 0.3           # ... and sharpness under this share of the recent median
SHARPNESS_HISTORY = 30         # recent good frames the median is taken over
MIN_HISTORY = 5


def quality_problem(gray: np.ndarray) -> str:
    """Why a frame is unusable for painting and registration, or '' when it is fine."""
    small = gray[::4, ::4]
    if float(small.std()) < 4.0:
        return "blank frame (no texture)"
    if float(((small >= 250) | (small <= 5)).mean()) > 0.6:
        return "over- or under-exposed frame"
    return ""


def sharpness(gray: np.ndarray) -> float:
    return float(cv2.Laplacian(gray[::2, ::2], cv2.CV_32F).var())


def along_across(gray: np.ndarray) -> float:
    """Gradient energy along travel (BEV columns) over across it: motion blur drives it towards 0,
    a smooth surface (low sharpness too) keeps it near 1."""
    g = gray[::2, ::2].astype(np.float32)
    gu = cv2.Sobel(g, cv2.CV_32F, 1, 0)
    gv = cv2.Sobel(g, cv2.CV_32F, 0, 1)
    return float(gu.var() / max(float(gv.var()), 1e-6))


class FrameQuality:
    """The check over a run: motion blur is judged against the sharpness of the recent good frames
    (a smooth surface is dull too, but not along travel only)."""

    def __init__(self) -> None:
        self._sharp: deque[float] = deque(maxlen=SHARPNESS_HISTORY)

    def check(self, gray: np.ndarray) -> str:
        """Why this BEV frame is unusable, or '' (a usable frame joins the sharpness history)."""
        problem = quality_problem(gray)
        if problem:
            return problem
        sharp = sharpness(gray)
        if len(self._sharp) >= MIN_HISTORY:
            med = float(np.median(self._sharp))
            if sharp < BLUR_SHARPNESS * med and along_across(gray) < BLUR_ANISOTROPY:
                return "motion blur (sharpness {:.0f} vs median {:.0f})".format(sharp, med)
        self._sharp.append(sharp)
        return ""
