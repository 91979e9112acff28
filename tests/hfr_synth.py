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


def make_bundle(root, length_px: int = 900, width_px: int = 300, tile_px: int = 256, crack: bool = True,
                detections: bool = True, crack_width_px: int = 3, seed: int = 0, rle: bool = False,
                gap_px: tuple[int, int] | None = None):
    """A minimal bundle plus a strip (tiles through StripStore) with one long crack.

    The crack runs along chainage across several tiles; ``detections.jsonl`` holds coarse
    instances (one per 200 px of crack, polygons in strip pixels) as an on-board detector
    would write them. ``gap_px`` (from, to): the crack is missing over those strip columns, in the
    image and the detections alike. Returns (bundle path, truth mask in strip pixels from (0, 0)).
    """
    import json
    from pathlib import Path

    from vision.camera_model import CameraModel
    from vision.strip_store import RunMapping, StripStore

    b = Path(root)
    (b / "frames").mkdir(parents=True, exist_ok=True)
    (b / "frames.csv").write_text("index,t_ns,file\n")
    (b / "speed.csv").write_text("t_ns,speed_mps,distance_m\n0,0.5,0.0\n1000000000,0.5,0.9\n")
    CameraModel.default().save(b / "camera.yaml")
    truth = crack_truth(width_px, length_px, crack_width_px, amp_px=20.0) if crack else np.zeros((width_px, length_px), bool)
    if gap_px is not None:
        truth[:, gap_px[0]:gap_px[1]] = False
    g = road(width_px, length_px, seed)
    soft = cv2.GaussianBlur(truth.astype(np.float32), (0, 0), 0.6)
    img = cv2.cvtColor(np.clip(g - 60 * soft, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    valid = np.ones(truth.shape, bool)
    with StripStore.create(b, mm_per_px=1.0, tile_px=tile_px) as store:
        store.set_mapping(RunMapping.uniform(1.0, 1.0, length_px))
        store.write_region(0, 0, img, valid)
    if detections:
        coarse = coarse_seed(truth, grow_px=3, gap=None)
        lines = []
        for x0 in range(0, length_px, 200):
            part = np.zeros_like(coarse)
            part[:, x0:x0 + 200] = coarse[:, x0:x0 + 200]
            if not part.any():
                continue
            cs, _ = cv2.findContours(part.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for c in cs:
                x, y, w, h = cv2.boundingRect(c)
                if rle:   # exactly what the on-board worker writes
                    from vision.detect_worker import rle_encode
                    crop = part[y:y + h, x:x + w]
                    lines.append(json.dumps({"crack_id": 1, "bbox_px": [x, y, x + w, y + h], "confidence": 0.8,
                                             "mask": {"format": "rle", "size": [h, w], "counts": rle_encode(crop)}}))
                else:
                    lines.append(json.dumps({"event": "detection", "bbox": [x, y, x + w, y + h], "confidence": 0.8,
                                             "mask": {"polygon": c.reshape(-1, 2).tolist()}}))
        (b / "detections.jsonl").write_text("\n".join(lines) + ("\n" if lines else ""))
    return b, truth
