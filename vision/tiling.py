"""Tiled detection of large inputs and merging of instances into physical cracks.

A strip stretch or a high-resolution frame is cut into model-sized tiles that overlap, so a crack
on a tile border is seen whole by at least one tile. Instances from all tiles (and, through
:func:`merge_instances`, from overlapping frames) are grouped when their masks touch; a group
becomes one instance whose mask is the confidence-weighted vote of its members over the pixels
each member's tile actually saw, and whose confidence is the area-weighted mean. Members and
groups below the minimum confidence (0.3) are dropped, so one physical crack is one instance.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.crack_joining import UnionFind
from vision.multiscale import check_scales, combine_passes, rescale_instance, resize_for_pass
from vision.yolo_seg import Instance, YoloSegModel

MIN_CONFIDENCE = 0.3


@dataclass
class Seen:
    """An instance in global pixels plus the window (x0, y0, x1, y1) of the tile that produced it."""
    instance: Instance
    window: tuple[int, int, int, int]


def tile_origins(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles covering [0, length) with at least `overlap` px shared."""
    if length <= tile:
        return [0]
    step = max(1, tile - overlap)
    starts = list(range(0, length - tile, step)) + [length - tile]
    return sorted(set(starts))


def _shift(inst: Instance, dx: int, dy: int) -> Instance:
    x0, y0, x1, y1 = inst.box
    return Instance((x0 + dx, y0 + dy, x1 + dx, y1 + dy), inst.mask, inst.confidence, inst.class_id,
                    inst.probability)


def _touching(a: Instance, b: Instance, gap_px: int) -> bool:
    ax0, ay0, ax1, ay1 = a.box
    bx0, by0, bx1, by1 = b.box
    x0, y0 = max(ax0, bx0) - gap_px, max(ay0, by0) - gap_px
    x1, y1 = min(ax1, bx1) + gap_px, min(ay1, by1) + gap_px
    if x1 <= x0 or y1 <= y0:
        return False
    # compare the masks on the shared window, a's mask grown by gap_px
    def crop(inst: Instance) -> np.ndarray:
        out = np.zeros((y1 - y0, x1 - x0), bool)
        ix0, iy0, ix1, iy1 = inst.box
        sx0, sy0 = max(ix0, x0), max(iy0, y0)
        sx1, sy1 = min(ix1, x1), min(iy1, y1)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = inst.mask[sy0 - iy0:sy1 - iy0, sx0 - ix0:sx1 - ix0]
        return out
    ma, mb = crop(a), crop(b)
    if not ma.any() or not mb.any():
        return False
    k = 2 * gap_px + 1
    grown = cv2.dilate(ma.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    return bool((grown & mb).any())


def box_pairs(boxes: list[tuple[int, int, int, int]], gap_px: int) -> list[tuple[int, int]]:
    """(i, j), i < j, of the boxes that overlap once grown by ``gap_px``: the only pairs whose
    masks can touch (a numpy sweep, not a Python loop over every pair)."""
    if len(boxes) < 2:
        return []
    b = np.asarray(boxes, np.int64)
    out = []
    for i in range(len(b) - 1):
        r = b[i + 1:]
        hit = ((np.maximum(r[:, 0], b[i, 0]) - gap_px < np.minimum(r[:, 2], b[i, 2]) + gap_px)
               & (np.maximum(r[:, 1], b[i, 1]) - gap_px < np.minimum(r[:, 3], b[i, 3]) + gap_px))
        out.extend((i, i + 1 + int(k)) for k in np.nonzero(hit)[0])
    return out


def touching_groups(instances: list[Instance], gap_px: int) -> UnionFind:
    """Union-find over ``instances`` (by index) joining those whose masks touch within ``gap_px``."""
    uf = UnionFind()
    for i, j in box_pairs([x.box for x in instances], gap_px):
        if uf.find(i) != uf.find(j) and _touching(instances[i], instances[j], gap_px):
            uf.union(i, j)
    return uf


def merge_instances(seen: list[Seen], min_confidence: float = MIN_CONFIDENCE,
                    gap_px: int = 2) -> list[Instance]:
    """Group touching instances and aggregate each group into one instance (see module doc)."""
    seen = [s for s in seen if s.instance.confidence >= min_confidence]
    n = len(seen)
    uf = touching_groups([s.instance for s in seen], gap_px)
    groups: dict[int, list[Seen]] = {}
    for i in range(n):
        groups.setdefault(uf.find(i), []).append(seen[i])
    merged = []
    for members in groups.values():
        inst = _aggregate(members)
        if inst is not None and inst.confidence >= min_confidence:
            merged.append(inst)
    merged.sort(key=lambda m: -m.confidence)
    return merged


def _aggregate(members: list[Seen]) -> Instance | None:
    if len(members) == 1:
        return members[0].instance
    x0 = min(m.instance.box[0] for m in members); y0 = min(m.instance.box[1] for m in members)
    x1 = max(m.instance.box[2] for m in members); y1 = max(m.instance.box[3] for m in members)
    votes = np.zeros((y1 - y0, x1 - x0), np.float32)
    seen_weight = np.zeros_like(votes)
    prob = None
    if all(m.instance.probability is not None for m in members):
        # the group's mask probability: the highest any member gives each pixel
        prob = np.zeros_like(votes)
        for m in members:
            ix0, iy0, ix1, iy1 = m.instance.box
            sub = prob[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
            np.maximum(sub, m.instance.probability, out=sub)
    # one vote per tile: a tile's answer at a pixel is the union of its members there
    by_window: dict[tuple[int, int, int, int], list[Instance]] = {}
    for m in members:
        by_window.setdefault(m.window, []).append(m.instance)
    for (wx0, wy0, wx1, wy1), insts in by_window.items():
        c = max(i.confidence for i in insts)
        union = np.zeros_like(votes, dtype=bool)
        for i in insts:
            ix0, iy0, ix1, iy1 = i.box
            union[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] |= i.mask
        sx0, sy0, sx1, sy1 = max(wx0, x0), max(wy0, y0), min(wx1, x1), min(wy1, y1)
        if sx1 > sx0 and sy1 > sy0:
            seen_weight[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] += c
        votes += c * union
    mask = votes >= 0.5 * np.maximum(seen_weight, 1e-6)
    mask &= votes > 0
    if not mask.any():
        return None
    areas = np.array([m.instance.area_px for m in members], np.float64)
    confs = np.array([m.instance.confidence for m in members])
    conf = float((areas * confs).sum() / max(areas.sum(), 1.0))
    ys, xs = np.nonzero(mask)
    bx0, by0, bx1, by1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    return Instance((int(x0 + bx0), int(y0 + by0), int(x0 + bx1), int(y0 + by1)),
                    mask[by0:by1, bx0:bx1], conf, members[0].instance.class_id,
                    None if prob is None else prob[by0:by1, bx0:bx1])


class TiledDetector:
    """Runs a YoloSegModel over inputs of any size: one pass when it fits, overlapping tiles otherwise;
    and once per scale when the model's decode settings ask for more than one (vision.multiscale)."""

    def __init__(self, model: YoloSegModel, overlap_frac: float = 0.25,
                 min_confidence: float = MIN_CONFIDENCE, scales=None, scales_mask_threshold: float | None = None):
        """``scales`` None = the model's decode settings' (one pass at 1.0 without settings), [1.0] =
        one pass at the model's mask threshold; ``scales_mask_threshold``: the threshold of the passes'
        mean probability, None = the decode settings' for their scales (else the model's)."""
        self.model = model
        self.overlap_frac = overlap_frac
        self.min_confidence = min_confidence
        decode = getattr(model, "decode", None)
        if scales is None:
            scales = decode.scales if decode is not None else (1.0,)
        self.scales = check_scales(scales)
        if scales_mask_threshold is None:
            fitted = decode is not None and tuple(decode.scales) == self.scales
            scales_mask_threshold = decode.scales_mask_threshold if fitted else None
        self.scales_mask_threshold = scales_mask_threshold or model.mask_threshold
        # the passes are averaged on their mask probability; the caller's choice is kept for the output
        self.keep_probability = bool(getattr(model, "keep_probability", False))
        if self.multiscale:
            model.keep_probability = True

    @property
    def multiscale(self) -> bool:
        return self.scales != (1.0,)

    def close(self) -> None:
        self.model.close()

    def __enter__(self) -> "TiledDetector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def detect_seen(self, image_bgr: np.ndarray, valid: np.ndarray | None = None,
                    one_pass_up_to: float = 1.25, near_boxes: list | None = None) -> list[Seen]:
        """Raw per-tile instances in image pixels (tiles with no valid pixel are skipped, and with
        ``near_boxes`` those that meet none of the boxes)."""
        if near_boxes is not None and not near_boxes:
            return []
        h, w = image_bgr.shape[:2]
        tw, th = self.model.input_size
        # a frame a little larger than the model is still one pass (the letterbox downsizes it)
        if w <= tw * one_pass_up_to and h <= th * one_pass_up_to:
            return [Seen(i, (0, 0, w, h)) for i in self.model.predict(image_bgr, valid)]
        out = []
        for y in tile_origins(h, th, int(th * self.overlap_frac)):
            for x in tile_origins(w, tw, int(tw * self.overlap_frac)):
                window = (x, y, min(x + tw, w), min(y + th, h))
                if valid is not None and not valid[window[1]:window[3], window[0]:window[2]].any():
                    continue
                if near_boxes is not None and not any(b[0] < window[2] and b[2] > window[0] and b[1] < window[3]
                                                      and b[3] > window[1] for b in near_boxes):
                    continue
                tile = image_bgr[window[1]:window[3], window[0]:window[2]]
                tile_valid = None if valid is None else valid[window[1]:window[3], window[0]:window[2]]
                out.extend(Seen(_shift(i, x, y), window) for i in self.model.predict(tile, tile_valid))
        return out

    def detect(self, image_bgr: np.ndarray, valid: np.ndarray | None = None) -> list[Instance]:
        """Merged instances (one per physical crack) in image pixels."""
        if not self.multiscale:
            return merge_instances(self.detect_seen(image_bgr, valid), self.min_confidence)
        return self.decode_passes(self.pass_seen(image_bgr, valid), image_bgr.shape[:2], self.scales_mask_threshold)

    def pass_seen(self, image_bgr: np.ndarray, valid: np.ndarray | None = None,
                  lowest_threshold: float | None = None) -> list[tuple[float, list[Seen]]]:
        """Per scale: the raw per-tile instances in that pass's pixels. A later pass skips the tiles
        where the first found nothing, when the passes' mean cannot reach the threshold there
        (``lowest_threshold``, default the detector's own, above (K - 1) / K for K passes): exact."""
        t = self.scales_mask_threshold if lowest_threshold is None else lowest_threshold
        k = len(self.scales)
        out: list[tuple[float, list[Seen]]] = []
        for s in self.scales:
            boxes = None
            if out and k * t > k - 1:
                s0 = out[0][0]
                boxes = [tuple(v * s / s0 for v in x.instance.box) for x in out[0][1]
                         if x.instance.confidence >= self.min_confidence]
            if s == 1.0:
                out.append((s, self.detect_seen(image_bgr, valid, near_boxes=boxes)))
            else:
                img, v = resize_for_pass(image_bgr, valid, s)
                # a pass scaled up is tiled at the model's size: a letterbox would scale it back down
                out.append((s, self.detect_seen(img, v, one_pass_up_to=1.0, near_boxes=boxes)))
        return out

    def decode_passes(self, passes: list[tuple[float, list[Seen]]], shape: tuple[int, int],
                      threshold: float) -> list[Instance]:
        """The instances of :meth:`pass_seen`'s passes at mask threshold ``threshold`` (which may
        differ from the model's, to fit it: the masks are re-drawn from the probability)."""
        if [s for s, _ in passes] == [1.0]:
            seen = passes[0][1]
            if threshold != self.model.mask_threshold:
                seen = [Seen(rescale_instance(x.instance, 1.0, shape, threshold), x.window) for x in seen]
            return merge_instances(seen, self.min_confidence)
        per_pass = []
        for s, seen in passes:
            insts = (rescale_instance(x.instance, s, shape, threshold) for x in seen
                     if x.instance.confidence >= self.min_confidence)
            per_pass.append([i for i in insts if i is not None])
        out = combine_passes(per_pass, threshold, min_confidence=self.min_confidence)
        if not self.keep_probability:
            out = [Instance(i.box, i.mask, i.confidence, i.class_id) for i in out]
        return out
