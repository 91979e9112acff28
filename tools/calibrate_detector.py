"""Fit a detector's decode settings (score calibration, mask threshold) on the TRAINING photos.

    python -m tools.calibrate_detector --model vision/models/crack-yolov8n-seg.onnx \
        --split models/split.json

The set: the training photographs of every dataset of the split (CrackForest, DeepCrack), and the
same photographs with their cracks painted out (drivers.sim.road.remove_crack, as the simulator
makes crack-free road), because a rover drives mostly over sound pavement and every labelled
photograph has a crack. For every mask threshold of the grid: the model's raw instances are
labelled "crack" when at least half of their mask lies within 2 px of a labelled crack (never,
on a painted-out photo), a Platt scaling of the raw scores is fitted to those labels, and the
whole detector (calibrated scores, the 0.3 floor, tiling and merging) is scored per dataset.
Objective, per dataset: the mean of exact F1 and 2-px F1 minus half the relative error of the
mean crack width (area / centreline length, vision.scoring), since the width decides severity;
averaged over the datasets so that neither drowns the other. The best threshold is written with
its calibration beside the model as ``<model>.decode.json`` (vision.detector_calibration). The
validation photographs named in the split are never read. The last line printed is the
settings as JSON.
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

from core.errors import ModelError, RoverError
from vision.datasplit import labelled_pairs, load_split
from vision.decode_fit import WIDTH_WEIGHT, fit_scales, objective, training_photos
from vision.model_files import resolve_model
from vision.scoring import Counts, read_pair
from vision.metrics import within_px
from vision.detector_calibration import (DecodeSettings, file_sha256, fit_platt, load_decode_settings,
                                         save_decode_settings)
from vision.photometric import PhotometricParams, fit_on_files
from vision.tiling import MIN_CONFIDENCE, Seen, merge_instances
from vision.yolo_seg import Instance, YoloSegModel, instances_to_mask

CRACK_SHARE = 0.5       # an instance is a crack when this share of its mask is near a labelled crack
NEAR_PX = 2.0


RAW_FLOOR = 0.01         # raw score of the weakest instance the Platt fit sees
CANDIDATE_FLOOR = 1e-4   # raw score down to which candidates are kept for the calibrated detector


def candidates(model: YoloSegModel, photos) -> list[list[Instance]]:
    """Every photo's raw instances down to CANDIDATE_FLOOR with their mask probability: decoded
    once, then thresholded for each grid point. NMS keeps the strongest first and the model keeps
    its ``max_instances`` strongest, so what a decode at any higher floor gives is a prefix of
    this list."""
    model.decode, model.confidence, model.keep_probability = None, CANDIDATE_FLOOR, True
    return [model.predict(img) for img, _ in photos]


def at_threshold(found: list[Instance], t: float, raw_floor: float, cap: int) -> list[Instance]:
    """What a decode at raw floor ``raw_floor`` and mask threshold ``t`` gives: the ``cap``
    strongest candidates above the floor (as YoloSegModel's max_instances), empty masks dropped."""
    out = []
    for i in [c for c in found if c.confidence >= raw_floor][:cap]:
        m = i.probability > t
        if m.any():
            out.append(Instance(i.box, m, i.confidence, i.class_id, i.probability))
    return out


def calibrate(model_path: Path, split: Path, thresholds: list[float], floor: float,
              datasets: list[str] | None = None, data: Path | None = None, say=print,
              max_photos: int = 0, photometric_mode: str = "clamp") -> DecodeSettings:
    sets = training_photos(split, datasets, data, max_photos)
    sha = file_sha256(model_path)
    # the input normalisation first: the scores are calibrated on what the model will be fed
    photometric = photometric_targets(split, datasets, data, photometric_mode)
    model = YoloSegModel(model_path, calibrated=False, mask_threshold=min(thresholds), photometric=photometric)
    cap = model.max_instances
    found = {name: candidates(model, photos) for name, photos in sets.items()}
    model.close()
    near = {name: [within_px(truth, NEAR_PX) for _, truth in photos] for name, photos in sets.items()}
    best: tuple[float, DecodeSettings] | None = None
    for mt in thresholds:
        scores, labels = [], []
        for name, fs in found.items():
            for f, nr in zip(fs, near[name]):
                for inst in at_threshold(f, mt, RAW_FLOOR, cap):
                    x0, y0, x1, y1 = inst.box
                    scores.append(inst.confidence)
                    labels.append(nr[y0:y1, x0:x1][inst.mask].mean() >= CRACK_SHARE)
        scores_a, labels_a = np.array(scores), np.array(labels, float)
        try:
            a, b = fit_platt(scores_a, labels_a)
        except ModelError as e:      # at this threshold the masks no longer tell cracks apart
            say(f"mask threshold {mt:.2f}: skipped, {e}")
            continue
        s = DecodeSettings(sha, mt, a, b, photometric=None if photometric is None else photometric.to_dict())
        per = {}
        for name, photos in sets.items():
            c = Counts()
            for (img, truth), f in zip(photos, found[name]):
                insts = at_threshold(f, mt, s.raw_score_for(floor), cap)
                cal = [Seen(Instance(i.box, i.mask, float(s.calibrate(np.array([i.confidence]))[0]), i.class_id),
                            (0, 0, img.shape[1], img.shape[0])) for i in insts]
                c.add(instances_to_mask(merge_instances(cal, floor), img.shape[:2]), truth)
            per[name] = c.metrics()
        obj = float(np.mean([objective(m) for m in per.values()]))
        say(f"mask threshold {mt:.2f}: {len(scores_a)} instances ({int(labels_a.sum())} cracks), "
            f"p = sigmoid({a:.3f} logit(s) {b:+.3f}), floor {floor} = raw {s.raw_score_for(floor):.4f}; "
            + "; ".join(f"{n} F1 {m['f1']:.3f} / 2-px {m['f1_tol2']:.3f} / width {m.get('width_error', 0):+.1%}"
                        for n, m in per.items()) + f"; objective {obj:.4f}")
        s.fitted_on = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                       "split": str(split), "datasets": list(sets),
                       "training_images": {n: len(p) // 2 for n, p in sets.items()},
                       "crack_free_images": {n: len(p) // 2 for n, p in sets.items()},
                       "instances": int(len(scores_a)), "crack_instances": int(labels_a.sum()),
                       "crack_rule": f">= {CRACK_SHARE:.0%} of the mask within {NEAR_PX:g} px of a labelled crack",
                       "floor": floor, "floor_raw_score": round(s.raw_score_for(floor), 4),
                       "grid_mask_threshold": thresholds,
                       "objective": f"mean over datasets of (exact F1 + 2-px F1) / 2 - {WIDTH_WEIGHT} |width error|",
                       "train": {n: {"f1": round(m["f1"], 4), "f1_tol2": round(m["f1_tol2"], 4),
                                     "width_error": round(m.get("width_error", 0.0), 4)} for n, m in per.items()},
                       "train_objective": round(obj, 4)}
        if best is None or obj > best[0]:
            best = (obj, s)
    if best is None:
        raise ModelError(f"{model_path}: no mask threshold of {thresholds} gives usable scores")
    if best[1].raw_score_for(floor) < CANDIDATE_FLOOR:
        raise RoverError(f"the calibrated floor {floor} is a raw score below {CANDIDATE_FLOOR}: "
                         "candidates were cut too early")
    return best[1]


def add_photometric(model_path: Path, split: Path, datasets: list[str] | None = None,
                    data: Path | None = None, mode: str = "clamp") -> tuple[Path, PhotometricParams | None]:
    """Fit the input normalisation's targets on the split's training photos into the model's
    existing decode settings; ModelError when it has none."""
    s = load_decode_settings(model_path)
    if s is None:
        raise ModelError(f"{model_path} has no decode settings to add the photometric targets to: calibrate it first")
    p = photometric_targets(split, datasets, data, mode)
    s.photometric = None if p is None else p.to_dict()
    s.fitted_on = dict(s.fitted_on or {}, photometric={"split": str(split), "part": "train", "mode": mode,
                                                       "datasets": datasets or list(load_split(split))})
    return save_decode_settings(model_path, s), p


PHOTOMETRIC_MODES = ("off", "target", "clamp", "flat+clamp")
FLAT_SIGMA_FRAC = 0.125      # flat+clamp: the illumination blurred over an eighth of the photo's side


def photometric_targets(split: Path, datasets: list[str] | None = None, data: Path | None = None,
                        mode: str = "clamp") -> PhotometricParams | None:
    """The input normalisation's targets from the split's training photos as shot (not the
    painted-out copies), every dataset's photos pooled; ``mode`` (vision.photometric): ``target``
    brings every photo to the medians, ``clamp`` only into the photos' 5-95 % range, ``off``: None."""
    if mode not in PHOTOMETRIC_MODES:
        raise RoverError(f"photometric mode must be one of {', '.join(PHOTOMETRIC_MODES)}, not {mode!r}")
    if mode == "off":
        return None
    photos = [i for name, sp in load_split(split).items() if not datasets or name in datasets
              for i, _ in labelled_pairs(sp, "train", data)]
    return fit_on_files(photos, clamp=mode != "target", flat_sigma_frac=FLAT_SIGMA_FRAC if mode == "flat+clamp" else 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.calibrate_detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=None, help="ONNX file (default: the shipped one)")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"), help="split file (vision.datasplit)")
    ap.add_argument("--datasets", default="", help="comma-separated datasets of the split (default: all)")
    ap.add_argument("--data", type=Path, default=None, help="folder of the split's only dataset, if it names none")
    ap.add_argument("--max-photos", type=int, default=0,
                    help="at most this many training photos per dataset (a seeded sample; 0 = all)")
    ap.add_argument("--mask-thresholds", default="0.5,0.6,0.7,0.75,0.8,0.85,0.9")
    ap.add_argument("--floor", type=float, default=MIN_CONFIDENCE, help="calibrated confidence floor")
    ap.add_argument("--photometric", choices=PHOTOMETRIC_MODES, default="clamp",
                    help="the detector's input normalisation fitted with the settings (vision.photometric)")
    ap.add_argument("--scales", default="",
                    help="fit the multi-scale decode instead (vision.multiscale): semicolon-separated scale sets, "
                         "e.g. '1;1,1.333;1,1.5', each scored at every --mask-thresholds on the training photos; "
                         "the best set and threshold are written into the model's existing decode settings")
    ap.add_argument("--photometric-only", action="store_true",
                    help="only fit the input normalisation's targets on the training photos and add them to "
                         "the model's existing decode settings (score calibration and mask threshold kept)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    try:
        model = resolve_model(args.model)
        if args.photometric_only:
            path, p = add_photometric(model, args.split, [d for d in args.datasets.split(",") if d] or None,
                                      args.data, args.photometric)
            print(f"calibrate_detector: {path}: " + ("no photometric normalisation" if p is None else
                  f"photometric targets median luma {p.median_luma:.1f}, luma spread {p.std_luma:.2f}"
                  + (f", ranges {p.median_luma_range} / {p.std_luma_range}" if p.median_luma_range else "")))
            return 0
        if args.scales:
            try:
                sets = [[float(x) for x in part.split(",")] for part in args.scales.split(";") if part.strip()]
            except ValueError:
                raise RoverError(f"--scales {args.scales!r}: expected e.g. '1;1,1.333'") from None
            s, _ = fit_scales(model, args.split, sets, [float(x) for x in args.mask_thresholds.split(",")], args.floor,
                              [d for d in args.datasets.split(",") if d] or None, args.data, args.max_photos)
            path = save_decode_settings(model, s)
            print(f"wrote {path}: scales {s.scales}, their mask threshold {s.scales_mask_threshold}")
            print(json.dumps(dataclasses.asdict(s)))
            return 0
        s = calibrate(model, args.split, [float(x) for x in args.mask_thresholds.split(",")], args.floor,
                      [d for d in args.datasets.split(",") if d] or None, args.data, max_photos=args.max_photos,
                      photometric_mode=args.photometric)
        path = save_decode_settings(model, s)
    except RoverError as e:
        print(f"calibrate_detector: {e}", file=sys.stderr)
        return 1
    print(f"wrote {path}: mask threshold {s.mask_threshold}, calibration a {s.platt_a:.3f} b {s.platt_b:+.3f}")
    print(json.dumps(dataclasses.asdict(s)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
