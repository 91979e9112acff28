"""rover-eval: score a crack segmenter against 0/255 masks.

    rover-eval --images DIR --masks DIR --variant yolo [--json] [--save DIR]

Pixel-level precision, recall, F1 and IoU of the crack class aggregated over the whole set,
exact and with a 2-pixel tolerance (a predicted pixel within 2 px of a true one is correct; a
true pixel within 2 px of a predicted one is found). ``iou_tol2`` = f1_tol2 / (2 - f1_tol2),
the identity that links exact IoU and F1. ``seconds`` is the wall time of the predictions alone.

Variants live in ``VARIANTS``: name -> factory() returning a callable(image_bgr) -> 0/255 mask.
Factories run lazily, so a variant whose model is missing only fails when it is asked for.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from rover.errors import RoverError, VisionError
from vision.metrics import within_px

Segmenter = Callable[[np.ndarray], np.ndarray]
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
TOLERANCE_PX = 2.0
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "crack-yolov8n-seg.onnx"


def yolo_detector(model_path: Path = DEFAULT_MODEL, confidence: float = 0.3, keep_probability: bool = False):
    """A model file as a tiled detector: its decode settings, the floor ``confidence``, one thread."""
    from vision.tiling import TiledDetector
    from vision.yolo_seg import YoloSegModel
    model = YoloSegModel(model_path, confidence=confidence, threads=1, keep_probability=keep_probability)
    return TiledDetector(model, min_confidence=confidence)


def yolo_segmenter(model_path: Path = DEFAULT_MODEL, confidence: float = 0.3) -> Segmenter:
    """A model file as a segmenter (the union of its instance masks)."""
    from vision.yolo_seg import instances_to_mask
    detector = yolo_detector(model_path, confidence)
    return lambda img: instances_to_mask(detector.detect(img), img.shape[:2])


def yolo_seed_maps(model_path: Path = DEFAULT_MODEL, params=None):
    """A model file as HFR seeds: ``img -> SeedWindow``, stage 1 exactly as rover-hfr does it
    (``params``: vision.hfr.seeds.SeedParams, default the shipped HFR file's), with the model's
    mask probability; the detector's floor is ``params.min_confidence``."""
    from vision.hfr.refine import load_hfr_config
    from vision.hfr.seeds import seeds_from_detections
    params = params or load_hfr_config().seeds
    detector = yolo_detector(model_path, params.min_confidence, keep_probability=True)
    return lambda img: seeds_from_detections(detector.detect(img), img.shape[:2], params)


def _yolo_factory() -> Segmenter:
    return yolo_segmenter()


def _classical_factory() -> Segmenter:
    from vision.classical import classical_mask
    return classical_mask


VARIANTS: dict[str, Callable[[], Segmenter]] = {
    "yolo": _yolo_factory,
    "classical": _classical_factory,
}


def _refined_factory(name: str) -> Callable[[], Segmenter]:
    # HFR ablation variants (vision/refine_variants.py), seeded by the detectors above
    def factory() -> Segmenter:
        from vision.refine_variants import make_variant
        return make_variant(name)
    return factory


for _name in ("yolo+dilation", "yolo+erosion", "yolo+hfr", "hfr-only"):
    VARIANTS[_name] = _refined_factory(_name)


class Counts:
    """Pixel counts summed over a set of images."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = 0
        self.pred_near = self.pred = self.true_near = self.true = 0

    def add(self, pred: np.ndarray, true: np.ndarray) -> None:
        p, t = pred > 0, true > 0
        self.tp += int((p & t).sum())
        self.fp += int((p & ~t).sum())
        self.fn += int((~p & t).sum())
        self.pred += int(p.sum())
        self.true += int(t.sum())
        self.pred_near += int((p & within_px(t, TOLERANCE_PX)).sum())
        self.true_near += int((t & within_px(p, TOLERANCE_PX)).sum())

    def metrics(self) -> dict[str, float]:
        precision = self.tp / max(self.tp + self.fp, 1)
        recall = self.tp / max(self.tp + self.fn, 1)
        f1 = _f1(precision, recall)
        p_tol = self.pred_near / max(self.pred, 1)
        r_tol = self.true_near / max(self.true, 1)
        f1_tol = _f1(p_tol, r_tol)
        return {"precision": precision, "recall": recall, "f1": f1,
                "iou": self.tp / max(self.tp + self.fp + self.fn, 1),
                "precision_tol2": p_tol, "recall_tol2": r_tol, "f1_tol2": f1_tol,
                "iou_tol2": f1_tol / (2.0 - f1_tol) if f1_tol > 0 else 0.0}


def _f1(p: float, r: float) -> float:
    return 2 * p * r / (p + r) if p + r > 0 else 0.0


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


def _read(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise VisionError(f"cannot read {path}")
    return img


def evaluate(images_dir: Path, masks_dir: Path, segmenter: Segmenter,
             save_dir: Path | None = None) -> dict:
    """Score segmenter on every image of images_dir; returns the metrics plus images and seconds."""
    pairs = pair_files(images_dir, masks_dir)
    counts = Counts()
    seconds = 0.0
    if save_dir is not None:
        save_dir.mkdir(parents=True, exist_ok=True)
    for img_path, mask_path in pairs:
        image = _read(img_path, cv2.IMREAD_COLOR)
        true = _read(mask_path, cv2.IMREAD_GRAYSCALE)
        if true.shape != image.shape[:2]:
            raise VisionError(f"mask {mask_path.name} is {true.shape[1]}x{true.shape[0]}, "
                              f"image {img_path.name} is {image.shape[1]}x{image.shape[0]}")
        t0 = time.perf_counter()
        pred = segmenter(image)
        seconds += time.perf_counter() - t0
        if save_dir is not None:
            cv2.imwrite(str(save_dir / f"{img_path.stem}.png"), np.where(pred > 0, 255, 0).astype(np.uint8))
        counts.add(pred, true > 127)
    out = counts.metrics()
    out.update(images=len(pairs), seconds=seconds)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rover-eval", description="Score a crack segmenter against 0/255 masks.")
    ap.add_argument("--images", required=True, type=Path)
    ap.add_argument("--masks", required=True, type=Path)
    ap.add_argument("--variant", default="yolo", help=f"one of {sorted(VARIANTS)}")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--save", type=Path, default=None, help="write predicted masks as DIR/<stem>.png")
    args = ap.parse_args(argv)
    if args.variant not in VARIANTS:
        print(f"rover-eval: unknown variant {args.variant!r}; known: {', '.join(sorted(VARIANTS))}", file=sys.stderr)
        return 2
    try:
        result = evaluate(args.images, args.masks, VARIANTS[args.variant](), args.save)
    except RoverError as e:
        print(f"rover-eval: {e}", file=sys.stderr)
        return 1
    ips = result["images"] / max(result["seconds"], 1e-9)
    print(f"{args.variant}: {result['images']} images, {ips:.1f} images/s")
    print(f"  exact: P {result['precision']:.3f} R {result['recall']:.3f} F1 {result['f1']:.3f} IoU {result['iou']:.3f}")
    print(f"  2-px : P {result['precision_tol2']:.3f} R {result['recall_tol2']:.3f} "
          f"F1 {result['f1_tol2']:.3f} IoU {result['iou_tol2']:.3f}")
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
