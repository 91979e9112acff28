"""Multi-scale decoding: the same photo seen at more than one scale, the mask probabilities averaged.

YOLOv8-seg draws its masks from prototypes 4x coarser than its input, so a 1-3 px crack's edge is
placed by a 4 px grid. A second pass over the photo upscaled (4/3 by default in the decode settings
that ask for it) samples the crack on a grid of another pitch and phase; averaging the two passes'
probabilities per pixel and thresholding the mean places the edges better and drops what only one
pass believed (the model's decode settings say which scales, fitted with the mask threshold on the
training photos, vision.decode_fit).

Per pass: its tiles' instances at or above the confidence floor are mapped back to the photo's
pixels (:func:`rescale_instance`). Across passes (:func:`combine_passes`): touching instances
form one group, whose probability is, per pixel, the mean over the passes of the highest probability
any of that pass's members gives there (0 where the pass found nothing), and whose mask is that mean
above the mask threshold; its confidence is the members' area-weighted mean.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from core.errors import VisionError
from vision.yolo_seg import Instance

SCALE_RANGE = (0.5, 2.0)


def check_scales(scales) -> tuple[float, ...]:
    """The scales as a tuple; VisionError for an empty list, duplicates or a scale out of range."""
    try:
        out = tuple(float(s) for s in scales)
    except (TypeError, ValueError) as e:
        raise VisionError(f"scales must be a list of numbers, got {scales!r}") from e
    if not out:
        raise VisionError("scales must name at least one scale")
    if len(set(out)) != len(out):
        raise VisionError(f"scales {list(out)} repeat a scale")
    bad = [s for s in out if not (SCALE_RANGE[0] <= s <= SCALE_RANGE[1])]
    if bad:
        raise VisionError(f"scale {bad[0]} is outside [{SCALE_RANGE[0]}, {SCALE_RANGE[1]}]")
    return out


def resize_for_pass(image_bgr: np.ndarray, valid: np.ndarray | None, scale: float):
    """The photo (and its valid pixels) as a pass at ``scale`` sees it."""
    h, w = image_bgr.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    img = cv2.resize(image_bgr, size, interpolation=cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA)
    v = None if valid is None else cv2.resize(valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return img, v


def rescale_instance(inst: Instance, scale: float, shape: tuple[int, int], threshold: float) -> Instance | None:
    """An instance found at ``scale`` in the photo's pixels (``shape`` h, w): its probability sampled
    bilinearly at the photo's pixel centres, its mask that probability above ``threshold``."""
    if inst.probability is None:
        raise VisionError("a multi-scale pass needs the instances' mask probability")
    if scale == 1.0:
        return Instance(inst.box, inst.probability > threshold, inst.confidence, inst.class_id, inst.probability)
    h, w = shape
    bx0, by0, bx1, by1 = inst.box
    x0, y0 = max(0, math.floor(bx0 / scale)), max(0, math.floor(by0 / scale))
    x1, y1 = min(w, math.ceil(bx1 / scale)), min(h, math.ceil(by1 / scale))
    if x1 <= x0 or y1 <= y0:
        return None
    us = ((np.arange(x0, x1) + 0.5) * scale - 0.5 - bx0).astype(np.float32)
    vs = ((np.arange(y0, y1) + 0.5) * scale - 0.5 - by0).astype(np.float32)
    map_x = np.broadcast_to(us[None, :], (y1 - y0, x1 - x0))
    map_y = np.broadcast_to(vs[:, None], (y1 - y0, x1 - x0))
    prob = cv2.remap(inst.probability.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return Instance((x0, y0, x1, y1), prob > threshold, inst.confidence, inst.class_id, prob)


def combine_passes(passes: list[list[Instance]], threshold: float, gap_px: int = 2,
                   min_confidence: float = 0.0) -> list[Instance]:
    """One instance per group of touching instances across the passes (see module doc); every
    instance in the photo's pixels with its probability. Strongest first."""
    # tiles of one pass that overlap take the higher probability (the pass's max), not a vote
    k = len(passes)
    from vision.tiling import touching_groups
    flat = [(p, inst) for p, insts in enumerate(passes) for inst in insts]
    uf = touching_groups([inst for _, inst in flat], gap_px)
    groups: dict[int, list[tuple[int, Instance]]] = {}
    for i, m in enumerate(flat):
        groups.setdefault(uf.find(i), []).append(m)
    out = []
    for members in groups.values():
        x0 = min(m.box[0] for _, m in members); y0 = min(m.box[1] for _, m in members)
        x1 = max(m.box[2] for _, m in members); y1 = max(m.box[3] for _, m in members)
        per_pass = np.zeros((k, y1 - y0, x1 - x0), np.float32)
        for p, m in members:
            mx0, my0, mx1, my1 = m.box
            sub = per_pass[p, my0 - y0:my1 - y0, mx0 - x0:mx1 - x0]
            np.maximum(sub, m.probability, out=sub)
        mean = per_pass.mean(axis=0)
        mask = mean > threshold
        if not mask.any():
            continue
        areas = np.array([max(m.area_px, 1) for _, m in members], np.float64)
        confs = np.array([m.confidence for _, m in members])
        conf = float((areas * confs).sum() / areas.sum())
        if conf < min_confidence:
            continue
        # the whole group box, as a single pass's padded box: the refinement reads the
        # probability around the mask too
        out.append(Instance((int(x0), int(y0), int(x1), int(y1)), mask, conf, members[0][1].class_id, mean))
    out.sort(key=lambda i: -i.confidence)
    return out
