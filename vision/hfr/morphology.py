"""Stage 3b, two-phase morphological conditioning driven by p_b.

Dilation phase: C1 grows from the seeds C0, one step at a time, into pixels with
p_b(lambda1) > k1 (recall). A step is an 8-neighbour ring (``growth: ring``) or, by default,
one pixel *along the local crack direction* (``growth: along``): a pixel is reached only from a
neighbour that lies along the structure-tensor orientation at that pixel, so the growth extends
crack ends and bridges gaps but does not fatten a crack sideways into its dark rim. (On CFD,
whose labels are 1-3 px wide, ring growth cost 2-px precision that the erosion could not win
back.) Erosion phase: C2 keeps the pixels of C1 with
p_b(lambda2) > k2, k2 > k1 (precision), and drops crumbs. Entropy feedback: when the
kept set is chaotic, its mean binary entropy of p_b above ``max_entropy`` (the kept
pixels are mostly coin flips), k2 is raised by ``k2_step`` until it is not, or
``k2_max`` is reached.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rover.configschema import opt
from vision.hfr.membership import Membership
from vision.hfr.seeds import drop_small

_RING = np.ones((3, 3), np.uint8)
_N_DIR = 4           # 0, 45, 90, 135 degrees: what a 3x3 element can tell apart


def _line_element(angle: float) -> np.ndarray:
    """3x3 structuring element: the centre and its two neighbours along ``angle``."""
    se = np.zeros((3, 3), np.uint8)
    se[1, 1] = 1
    dx, dy = int(round(np.cos(angle))), int(round(np.sin(angle)))
    se[1 + dy, 1 + dx] = se[1 - dy, 1 - dx] = 1
    return se


_LINES = [_line_element(k * np.pi / _N_DIR) for k in range(_N_DIR)]


@dataclass
class MorphologyParams:
    k1: float = opt(0.35, min=0.0, max=1.0, help="dilation threshold on p_b(lambda1)")
    k2: float = opt(0.55, min=0.0, max=1.0, help="erosion threshold on p_b(lambda2); must exceed k1")
    grow_steps: int = opt(4, min=0, max=64, help="steps (px) the dilation may add")
    growth: str = opt("along", choices=("along", "ring"), help="dilation step: along the crack direction, or a full ring")
    min_area_px: int = opt(10, min=0, max=100000, help="components of C2 smaller than this are crumbs")
    max_entropy_bits: float = opt(5.0, min=0.0, max=20.0, help="component-area entropy that counts as chaotic, bits")
    k2_step: float = opt(0.05, min=0.001, max=0.5, help="how much the feedback raises k2 per round")
    k2_max: float = opt(0.9, min=0.0, max=1.0, help="the feedback never raises k2 beyond this")

    def validate(self) -> None:
        from rover.errors import ConfigError
        if self.k2 <= self.k1:
            raise ConfigError(f"key 'k2': {self.k2} must exceed k1 ({self.k1})")


def dilate_phase(seed: np.ndarray, mem: Membership, roi: np.ndarray, params: MorphologyParams) -> np.ndarray:
    """C1: the seeds grown into neighbouring pixels with p_b(lambda1) > k1."""
    allowed = (mem.p(mem.lambda1) > params.k1) & roi
    c1 = seed.copy()
    along = params.growth == "along" and mem.theta is not None
    if along:
        bins = np.round((mem.theta % np.pi) / np.pi * _N_DIR).astype(np.int32) % _N_DIR
        sel = [bins == k for k in range(_N_DIR)]
    for _ in range(params.grow_steps):
        if along:
            u8 = c1.astype(np.uint8)
            reach = np.zeros_like(c1)
            for k in range(_N_DIR):
                reach |= sel[k] & (cv2.dilate(u8, _LINES[k]) > 0)
        else:
            reach = cv2.dilate(c1.astype(np.uint8), _RING) > 0
        ring = reach & ~c1 & allowed
        if not ring.any():
            break
        c1 |= ring
    return c1


def fragmentation_bits(mask: np.ndarray) -> float:
    """Shannon entropy (bits) of the areas of the connected components of ``mask``."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return 0.0
    a = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    p = a / a.sum()
    return float(-(p * np.log2(p)).sum())


def erode_phase(c1: np.ndarray, mem: Membership, params: MorphologyParams) -> tuple[np.ndarray, float]:
    """C2 and the k2 finally used (after the entropy feedback)."""
    p2 = mem.p(mem.lambda2)
    k2 = params.k2
    while True:
        c2 = drop_small(c1 & (p2 > k2), params.min_area_px)
        if not c2.any() or k2 + params.k2_step > params.k2_max + 1e-9:
            return c2, k2
        if fragmentation_bits(c2) <= params.max_entropy_bits:
            return c2, k2
        k2 += params.k2_step
