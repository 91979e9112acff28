"""Pixel scores of a crack segmenter against 0/255 label masks, and the width it measures.

Precision, recall, F1 and IoU of the crack class aggregated over a whole set, exact and with a
2-pixel tolerance (a predicted pixel within 2 px of a true one is correct; a true pixel within
2 px of a predicted one is found). ``iou_tol2`` = f1_tol2 / (2 - f1_tol2).

Width: a crack's mean width is its area over its centreline length (vision.metrics); over a set,
sum of areas over sum of lengths, predicted and labelled, so ``width_error`` is the relative
error of the width a report would give on these photos (photos carry no scale: pixels).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from core.errors import VisionError
from vision.datasplit import IMAGE_SUFFIXES
from vision.metrics import skeleton_length_px, within_px

Segmenter = Callable[[np.ndarray], np.ndarray]
TOLERANCE_PX = 2.0


def _f1(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


class MeanWidth:
    """A set's mean crack width: the sum of its masks' areas over the sum of their centreline lengths."""

    def __init__(self) -> None:
        self.area_px = 0
        self.length_px = 0.0

    def add(self, mask: np.ndarray) -> None:
        m = np.asarray(mask) > 0
        if m.any():
            self.area_px += int(m.sum())
            self.length_px += skeleton_length_px(m)

    @property
    def width_px(self) -> float:
        return self.area_px / self.length_px if self.length_px > 0 else 0.0

    def error(self, truth: "MeanWidth") -> float:
        """Relative error of this width against ``truth``'s (-1 when nothing was predicted, 0 when
        the truth has no crack)."""
        return self.width_px / truth.width_px - 1.0 if truth.length_px > 0 else 0.0


class Counts:
    """Pixel counts (and width sums) summed over a set of images."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = 0
        self.pred_near = self.pred = self.true_near = self.true = 0
        self.pred_width, self.true_width = MeanWidth(), MeanWidth()

    def add(self, pred: np.ndarray, true: np.ndarray, widths: bool = True) -> None:
        p, t = pred > 0, true > 0
        self.tp += int((p & t).sum())
        self.fp += int((p & ~t).sum())
        self.fn += int((~p & t).sum())
        self.pred += int(p.sum())
        self.true += int(t.sum())
        self.pred_near += int((p & within_px(t, TOLERANCE_PX)).sum())
        self.true_near += int((t & within_px(p, TOLERANCE_PX)).sum())
        if widths:
            self.pred_width.add(p)
            self.true_width.add(t)

    def metrics(self) -> dict[str, float]:
        precision = self.tp / max(self.tp + self.fp, 1)
        recall = self.tp / max(self.tp + self.fn, 1)
        f1 = _f1(precision, recall)
        p_tol = self.pred_near / max(self.pred, 1)
        r_tol = self.true_near / max(self.true, 1)
        f1_tol = _f1(p_tol, r_tol)
        out = {"precision": precision, "recall": recall, "f1": f1,
               "iou": self.tp / max(self.tp + self.fp + self.fn, 1),
               "precision_tol2": p_tol, "recall_tol2": r_tol, "f1_tol2": f1_tol,
               "iou_tol2": f1_tol / (2.0 - f1_tol) if f1_tol > 0 else 0.0}
        if self.true_width.length_px > 0:
            out.update(width_px=self.pred_width.width_px, true_width_px=self.true_width.width_px,
                       width_error=self.pred_width.error(self.true_width))
        return out


def pair_files(images_dir: Path, masks_dir: Path) -> list[tuple[Path, Path]]:
    """(image, mask) pairs matched by file stem; a missing mask is an error naming it."""
    if not images_dir.is_dir():
        raise VisionError(f"images folder {images_dir} does not exist")
    if not masks_dir.is_dir():
        raise VisionError(f"masks folder {masks_dir} does not exist")
    masks = {p.stem: p for p in masks_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    pairs = []
    for img in sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if img.stem not in masks:
            raise VisionError(f"no mask for image {img.name} in {masks_dir} (expected {img.stem}.png)")
        pairs.append((img, masks[img.stem]))
    if not pairs:
        raise VisionError(f"no JPEG/PNG images in {images_dir}")
    return pairs


def read_image(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise VisionError(f"cannot read {path}")
    return img


def read_pair(img_path: Path, mask_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(BGR photo, bool label); a label of another size is a VisionError naming both."""
    image = read_image(img_path, cv2.IMREAD_COLOR)
    true = read_image(mask_path, cv2.IMREAD_GRAYSCALE)
    if true.shape != image.shape[:2]:
        raise VisionError(f"mask {mask_path} is {true.shape[1]}x{true.shape[0]}, "
                          f"image {img_path.name} is {image.shape[1]}x{image.shape[0]}")
    return image, true > 127


def evaluate_pairs(pairs: list[tuple[Path, Path]], segmenter: Segmenter, save_dir: Path | None = None) -> dict:
    """Score ``segmenter`` on (image, mask) pairs; the metrics plus images and seconds."""
    counts = Counts()
    seconds = 0.0
    if save_dir is not None:
        save_dir.mkdir(parents=True, exist_ok=True)
    for img_path, mask_path in pairs:
        image, true = read_pair(img_path, mask_path)
        t0 = time.perf_counter()
        pred = segmenter(image)
        seconds += time.perf_counter() - t0
        if save_dir is not None:
            cv2.imwrite(str(save_dir / f"{img_path.stem}.png"), np.where(pred > 0, 255, 0).astype(np.uint8))
        counts.add(pred, true)
    out = counts.metrics()
    out.update(images=len(pairs), seconds=seconds)
    return out


def evaluate(images_dir: Path, masks_dir: Path, segmenter: Segmenter, save_dir: Path | None = None) -> dict:
    """Score ``segmenter`` on every image of images_dir against masks_dir/<stem>.png."""
    return evaluate_pairs(pair_files(images_dir, masks_dir), segmenter, save_dir)
