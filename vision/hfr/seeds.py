"""Stage 1, seeds: detector instances merged into the initial crack mask C0.

Instances are merged by confidence-weighted aggregation: a pixel is a seed when the
confidence-weighted share of the instances covering it, times their best confidence,
reaches ``min_confidence`` (0.3, the method's value). Instances below it never seed.
An instance covers its box, or with ``support_px`` only the part of its box within that many
pixels of its own mask: a tiled detector's merged group of a long crack can span a whole strip
window, and its box then out-votes a separate crack beside it (a 0.62 crack inside a 0.67
group's box reads 0.30, under the floor) although no member of the group looked there.
When the detector gives its mask probability, :func:`probability_map` merges it too (the
most probable answer at each pixel): the refinement uses it to tell the pixels the detector
is sure of from those it is not.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, NamedTuple

import cv2
import numpy as np

from core.configschema import opt


@dataclass
class SeedParams:
    min_confidence: float = opt(0.3, min=0.0, max=1.0, help="instances below this confidence never seed")
    min_area_px: int = opt(12, min=0, max=100000, help="seed components smaller than this are dropped")
    support_px: int = opt(0, min=0, max=1000,
                          help="an instance votes only within this many px of its own mask (0: its whole box)")


@dataclass
class Instance:
    """One detector instance in image coordinates: a mask crop at (x0, y0)."""
    x0: int
    y0: int
    mask: np.ndarray          # h x w bool (or probability in [0, 1])
    confidence: float
    probability: np.ndarray | None = None   # h x w float, the detector's mask probability


def merge_instances(instances: Iterable[Instance], shape: tuple[int, int],
                    params: SeedParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seed mask C0 (bool) and per-pixel seed confidence (float32) from instances."""
    params = params or SeedParams()
    h, w = shape
    weighted = np.zeros((h, w), np.float32)
    weight = np.zeros((h, w), np.float32)
    best = np.zeros((h, w), np.float32)
    for inst in instances:
        c = float(inst.confidence)
        if c < params.min_confidence:
            continue
        m = np.asarray(inst.mask, np.float32)
        if m.max(initial=0) > 1:
            m = m / 255.0
        y0, x0 = max(inst.y0, 0), max(inst.x0, 0)
        y1, x1 = min(inst.y0 + m.shape[0], h), min(inst.x0 + m.shape[1], w)
        if y1 <= y0 or x1 <= x0:
            continue
        crop = m[y0 - inst.y0: y1 - inst.y0, x0 - inst.x0: x1 - inst.x0]
        near = 1.0                                   # where the instance votes: its whole box
        if params.support_px > 0:
            k = 2 * params.support_px + 1
            near = cv2.dilate((crop >= 0.5).astype(np.uint8), np.ones((k, k), np.uint8)).astype(np.float32)
        weighted[y0:y1, x0:x1] += c * crop * near
        weight[y0:y1, x0:x1] += c * near
        best[y0:y1, x0:x1] = np.maximum(best[y0:y1, x0:x1], c * (crop >= 0.5))
    share = np.divide(weighted, weight, out=np.zeros_like(weighted), where=weight > 0)
    conf = share * best
    seed = drop_small(conf >= params.min_confidence, params.min_area_px)
    return seed, np.where(seed, conf, 0).astype(np.float32)


class SeedWindow(NamedTuple):
    """Stage 1's result for one image or strip window."""
    mask: np.ndarray                       # bool, C0
    confidence: np.ndarray                 # float32, per-pixel seed confidence
    probability: np.ndarray | None = None  # float32, the detector's mask probability, if known

    @classmethod
    def empty(cls, shape: tuple[int, int]) -> "SeedWindow":
        z = np.zeros(shape, bool)
        return cls(z, z.astype(np.float32), None)


def probability_map(instances: Iterable[Instance], shape: tuple[int, int],
                    params: SeedParams | None = None) -> np.ndarray | None:
    """Per-pixel mask probability (float32, max over the seeding instances); None when none of
    them has one (on-board detections stored as masks only). An instance without one, beside
    others with it, counts as sure of its mask (1) and of nothing around it (0)."""
    params = params or SeedParams()
    h, w = shape
    out = np.zeros((h, w), np.float32)
    known = False
    for inst in instances:
        if float(inst.confidence) < params.min_confidence:
            continue
        if inst.probability is None:
            p = (np.asarray(inst.mask, np.float32) >= 0.5).astype(np.float32)
        else:
            known = True
            p = np.asarray(inst.probability, np.float32)
        y0, x0 = max(inst.y0, 0), max(inst.x0, 0)
        y1, x1 = min(inst.y0 + p.shape[0], h), min(inst.x0 + p.shape[1], w)
        if y1 > y0 and x1 > x0:
            sub = out[y0:y1, x0:x1]
            np.maximum(sub, p[y0 - inst.y0: y1 - inst.y0, x0 - inst.x0: x1 - inst.x0], out=sub)
    return out if known else None


def seeds_from_detections(found: Iterable, shape: tuple[int, int], params: SeedParams | None = None) -> SeedWindow:
    """Stage 1 from detector instances (``box`` x0, y0, x1, y1, ``mask``, ``confidence`` and
    optionally ``probability``, as vision.yolo_seg gives them): the one conversion used for photos
    (rover-eval, calibration, benches) and for strips (rover-hfr detecting afresh)."""
    inst = [Instance(i.box[0], i.box[1], i.mask, i.confidence, getattr(i, "probability", None)) for i in found]
    return seed_window(inst, shape, params)


def seed_window(instances: list[Instance], shape: tuple[int, int], params: SeedParams | None = None) -> SeedWindow:
    """Stage 1 from instances in the window's pixels: merged seeds, confidence and probability."""
    params = params or SeedParams()
    seed, conf = merge_instances(instances, shape, params)
    return SeedWindow(seed, conf, probability_map(instances, shape, params))


def seeds_from_mask(mask: np.ndarray, confidence: float = 1.0,
                    params: SeedParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Seeds from a plain 0/255 (or bool) mask, e.g. a detector's semantic output."""
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., 0]
    return merge_instances([Instance(0, 0, (m > 0), confidence)], m.shape[:2], params)


def drop_small(mask: np.ndarray, min_area_px: int) -> np.ndarray:
    if min_area_px <= 1 or not mask.any():
        return mask.astype(bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area_px
    keep[0] = False
    return keep[lab]
