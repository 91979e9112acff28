"""Synthetic pavement with a crack of known geometry, shared by the HFR tests."""
from __future__ import annotations

import cv2
import numpy as np


def road(h: int = 200, w: int = 320, seed: int = 0, base: float = 150.0, noise: float = 8.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = base + noise * rng.standard_normal((h, w)).astype(np.float32)
    g = cv2.GaussianBlur(g, (0, 0), 0.8)
    return g


def crack_truth(h: int = 200, w: int = 320, width_px: int = 3, amp_px: float = 12.0) -> np.ndarray:
    """A gently winding crack running left to right (along chainage)."""
    m = np.zeros((h, w), np.uint8)
    xs = np.arange(10, w - 10)
    ys = (h / 2 + amp_px * np.sin(xs / 45.0)).astype(np.int32)
    cv2.polylines(m, [np.stack([xs, ys], 1).reshape(-1, 1, 2)], False, 255, width_px)
    return m > 0


def scene(h=200, w=320, width_px=3, depth=60.0, seed=0):
    """(bgr image, truth mask): a darker crack on noisy texture."""
    truth = crack_truth(h, w, width_px)
    g = road(h, w, seed)
    soft = cv2.GaussianBlur(truth.astype(np.float32), (0, 0), 0.6)
    g = np.clip(g - depth * soft, 0, 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), truth


def coarse_seed(truth: np.ndarray, grow_px: int = 4, gap=(140, 175)) -> np.ndarray:
    """What a coarse detector gives: a fat mask with a piece missing."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
    s = cv2.dilate(truth.astype(np.uint8), k) > 0
    if gap:
        s[:, gap[0]:gap[1]] = False
    return s
