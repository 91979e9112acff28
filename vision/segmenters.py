"""Crack segmenters and seed builders by name: what rover-eval scores, rover-hfr seeds from and
the benchmarks compare. Each is ``image_bgr -> 0/255 mask`` (or, for seeds, a SeedWindow).

| name | what |
| --- | --- |
| `yolo` | the YOLOv8-seg model (tiled, calibrated floor), union of its instance masks |
| `classical` | the classical baseline (no learning) |
| `yolo+dilation`, `yolo+erosion`, `yolo+hfr`, `hfr-only` | HFR variants (vision.refine_variants) |

Constructors run lazily (a missing model fails only when asked for); ``model`` picks any ONNX
file (default the shipped one, vision.model_files).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

Segmenter = Callable[[np.ndarray], np.ndarray]


def yolo_detector(model: str | Path | None = None, confidence: float = 0.3, keep_probability: bool = False,
                  scales=None):
    """A model file as a tiled detector: its decode settings, the floor ``confidence``, one thread;
    ``scales`` None = the decode settings' (vision.multiscale), [1.0] = one pass."""
    from vision.tiling import TiledDetector
    from vision.yolo_seg import YoloSegModel
    m = YoloSegModel(model, confidence=confidence, threads=1, keep_probability=keep_probability)
    return TiledDetector(m, min_confidence=confidence, scales=scales)


def yolo_segmenter(model: str | Path | None = None, confidence: float = 0.3, scales=None) -> Segmenter:
    """A model file as a segmenter (the union of its instance masks)."""
    from vision.yolo_seg import instances_to_mask
    detector = yolo_detector(model, confidence, scales=scales)
    return lambda img: instances_to_mask(detector.detect(img), img.shape[:2])


def yolo_seed_maps(model: str | Path | None = None, params=None):
    """A model file as HFR seeds: ``img -> SeedWindow``, stage 1 exactly as rover-hfr does it
    (``params``: vision.hfr.seeds.SeedParams, default the shipped HFR file's), with the model's
    mask probability; the detector's floor is ``params.min_confidence``."""
    from vision.hfr.refine import load_hfr_config
    from vision.hfr.seeds import seeds_from_detections
    params = params or load_hfr_config().seeds
    detector = yolo_detector(model, params.min_confidence, keep_probability=True)
    return lambda img: seeds_from_detections(detector.detect(img), img.shape[:2], params)


def classical_segmenter() -> Segmenter:
    from vision.classical import classical_mask
    return classical_mask


REFINED = ("yolo+dilation", "yolo+erosion", "yolo+hfr", "hfr-only")
NAMES = ("yolo", "classical") + REFINED


def make_segmenter(name: str, model: str | Path | None = None) -> Segmenter:
    """The segmenter ``name`` (one of NAMES) built now; ``model`` for the YOLO-based ones."""
    if name == "yolo":
        return yolo_segmenter(model)
    if name == "classical":
        return classical_segmenter()
    if name in REFINED:
        from vision.refine_variants import make_variant
        return make_variant(name, model=model)
    raise KeyError(f"unknown segmenter {name!r} (known: {', '.join(NAMES)})")


def factories(model: str | Path | None = None) -> dict[str, Callable[[], Segmenter]]:
    """Lazy constructors by name."""
    return {n: (lambda n=n: make_segmenter(n, model)) for n in NAMES}
