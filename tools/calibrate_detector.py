"""Fit a detector's decode settings (score calibration, mask threshold) on the TRAINING split.

    python -m tools.calibrate_detector --model models/crack-yolov8n-seg.onnx \\
        --data ../shared/data/cfd --split models/split.json

The set: the training photographs, and the same photographs with their cracks painted out
(drivers.sim.road.remove_crack, as the simulator makes crack-free road), because a rover drives
mostly over sound pavement and every CFD photograph has a crack: calibrated on CFD alone, every
instance would look like a crack. For every mask threshold of the grid: the model's raw
instances are labelled "crack" when at least half of their mask lies within 2 px of a labelled
crack (never, on a painted-out photo), a Platt scaling of the raw scores is fitted to those
labels, and the whole detector (calibrated scores, the 0.3 floor, tiling and merging) is scored
on the same set. The threshold
with the best mean of exact F1 and 2-px F1 is kept, and written with its calibration beside the
model as ``<model>.decode.json`` (vision.detector_calibration). The validation photographs
named in the split are never read. The last line printed is the settings as JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from drivers.sim.road import remove_crack
from rover.errors import RoverError
from tools.calibrate_hfr import training_stems
from tools.eval import Counts
from vision.metrics import within_px
from vision.detector_calibration import DecodeSettings, file_sha256, fit_platt, save_decode_settings
from vision.tiling import MIN_CONFIDENCE, TiledDetector
from vision.yolo_seg import YoloSegModel, instances_to_mask

CRACK_SHARE = 0.5       # an instance is a crack when this share of its mask is near a labelled crack
NEAR_PX = 2.0


def instance_labels(model: YoloSegModel, photos: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Raw scores of every instance the model finds, and whether each is a real crack."""
    scores, labels = [], []
    for img, truth in photos:
        near = within_px(truth, NEAR_PX)
        for inst in model.predict(img):
            x0, y0, x1, y1 = inst.box
            share = near[y0:y1, x0:x1][inst.mask].mean()
            scores.append(inst.confidence)
            labels.append(share >= CRACK_SHARE)
    return np.array(scores), np.array(labels, float)


def score_detector(model: YoloSegModel, photos, floor: float) -> dict:
    det = TiledDetector(model, min_confidence=floor)
    c = Counts()
    for img, truth in photos:
        c.add(instances_to_mask(det.detect(img), img.shape[:2]), truth)
    return c.metrics()


def calibrate(model_path: Path, data: Path, split: Path, thresholds: list[float], floor: float,
              say=print) -> DecodeSettings:
    stems = training_stems(split)
    photos = []
    for s in stems:
        img = cv2.imread(str(data / "images" / f"{s}.jpg"), cv2.IMREAD_COLOR)
        mask = cv2.imread(str(data / "masks" / f"{s}.png"), cv2.IMREAD_GRAYSCALE)
        if img is None or mask is None:
            raise RoverError(f"{data}: cannot read training photo {s} (images/{s}.jpg, masks/{s}.png)")
        photos.append((img, mask > 127))
    photos += [(remove_crack(img, truth), np.zeros_like(truth)) for img, truth in list(photos)]
    sha = file_sha256(model_path)
    # one session for the whole grid: each threshold first decodes raw, then calibrated
    model = YoloSegModel(model_path, calibrated=False)
    best: tuple[float, DecodeSettings] | None = None
    for mt in thresholds:
        model.mask_threshold, model.decode, model.confidence = mt, None, 0.01
        scores, labels = instance_labels(model, photos)
        a, b = fit_platt(scores, labels)
        s = DecodeSettings(sha, mt, a, b)
        model.decode, model.confidence = s, floor
        m = score_detector(model, photos, floor)
        objective = (m["f1"] + m["f1_tol2"]) / 2
        say(f"mask threshold {mt:.2f}: {len(scores)} instances ({int(labels.sum())} cracks), "
            f"p = sigmoid({a:.3f} logit(s) {b:+.3f}), floor {floor} = raw {s.raw_score_for(floor):.3f}; "
            f"train F1 {m['f1']:.3f} / 2-px F1 {m['f1_tol2']:.3f}")
        s.fitted_on = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                       "data": str(data), "split": str(split), "training_images": len(stems),
                       "crack_free_images": len(photos) - len(stems),
                       "instances": int(len(scores)), "crack_instances": int(labels.sum()),
                       "crack_rule": f">= {CRACK_SHARE:.0%} of the mask within {NEAR_PX:g} px of a labelled crack",
                       "floor": floor, "floor_raw_score": round(s.raw_score_for(floor), 4),
                       "grid_mask_threshold": thresholds, "objective": "mean of exact F1 and 2-px F1, pooled",
                       "train_f1": round(m["f1"], 4), "train_f1_tol2": round(m["f1_tol2"], 4),
                       "train_objective": round(objective, 4)}
        if best is None or objective > best[0]:
            best = (objective, s)
    assert best is not None
    return best[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.calibrate_detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=Path("models/crack-yolov8n-seg.onnx"))
    ap.add_argument("--data", type=Path, default=Path("../shared/data/cfd"), help="images/ and masks/")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"), help="JSON with a 'train' list")
    ap.add_argument("--mask-thresholds", default="0.5,0.6,0.7,0.75,0.8,0.85,0.9")
    ap.add_argument("--floor", type=float, default=MIN_CONFIDENCE, help="calibrated confidence floor")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    try:
        s = calibrate(args.model, args.data, args.split,
                      [float(x) for x in args.mask_thresholds.split(",")], args.floor)
        path = save_decode_settings(args.model, s)
    except RoverError as e:
        print(f"calibrate_detector: {e}", file=sys.stderr)
        return 1
    print(f"wrote {path}: mask threshold {s.mask_threshold}, calibration a {s.platt_a:.3f} b {s.platt_b:+.3f}")
    print(json.dumps(dataclasses.asdict(s)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
