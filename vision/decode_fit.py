"""What the detector's decode settings are fitted on and for: the training photos and the objective.

The set (:func:`training_photos`): the training photographs of every dataset of the split, and the
same photographs with their cracks painted out (drivers.sim.road.remove_crack, as the simulator
makes crack-free road), because a rover drives mostly over sound pavement and every labelled
photograph has a crack. The validation photographs of the split are never read.

Objective (:func:`objective`), per dataset: the mean of exact F1 and 2-px F1 minus half the
relative error of the mean crack width (area / centreline length, vision.scoring), since the width
decides severity; averaged over the datasets so that neither drowns the other.

:func:`fit_scales` chooses the multi-scale decode (vision.multiscale): which scales and the mask
threshold of their mean, keeping the model's score calibration, input normalisation and one-pass
mask threshold.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
from pathlib import Path

import numpy as np

from core.errors import ModelError, RoverError
from vision.datasplit import labelled_pairs, load_split
from vision.detector_calibration import DecodeSettings, load_decode_settings
from vision.scoring import Counts, read_pair

WIDTH_WEIGHT = 0.5       # objective cost of a relative width error (0.2 costs 0.1 F1)


def training_photos(split_path: Path, datasets: list[str] | None = None, data: Path | None = None,
                    max_photos: int = 0) -> dict[str, list]:
    """Per dataset: (photo, label) of its training part plus the painted-out copies; ``data`` is
    the folder of a split file's only dataset when it names none (the first format)."""
    from drivers.sim.road import remove_crack
    splits = load_split(split_path)
    if data is not None and len(splits) != 1:
        raise RoverError(f"{split_path}: --data is for a split of one dataset; this one has {', '.join(splits)}")
    out = {}
    for name, split in splits.items():
        if datasets and name not in datasets:
            continue
        pairs = labelled_pairs(split, "train", data)
        if 0 < max_photos < len(pairs):     # a seeded sample of the training photos, same each run
            pick = np.random.default_rng(0).choice(len(pairs), size=max_photos, replace=False)
            pairs = [pairs[int(i)] for i in sorted(pick)]
        photos = [read_pair(i, m) for i, m in pairs]
        photos += [(remove_crack(img, truth), np.zeros_like(truth)) for img, truth in list(photos)]
        out[name] = photos
    if not out:
        raise RoverError(f"{split_path}: none of the datasets {datasets} (has {', '.join(splits)})")
    return out


def objective(m: dict) -> float:
    return (m["f1"] + m["f1_tol2"]) / 2 - WIDTH_WEIGHT * abs(m.get("width_error", 0.0))


def fit_scales(model_path: Path, split: Path, scale_sets: list[list[float]], thresholds: list[float],
               floor: float, datasets: list[str] | None = None, data: Path | None = None,
               max_photos: int = 0, say=print) -> tuple[DecodeSettings, list[dict]]:
    """The best (scales, mask threshold) of the grid by :func:`objective` on the training photos,
    as the model's decode settings with only those two changed; and every grid point's figures.
    The model must already have decode settings (tools.calibrate_detector fits them first)."""
    from vision.tiling import TiledDetector
    from vision.yolo_seg import YoloSegModel, instances_to_mask
    base = load_decode_settings(model_path)
    if base is None:
        raise ModelError(f"{model_path} has no decode settings: calibrate it first (tools.calibrate_detector)")
    if not scale_sets or not thresholds:
        raise RoverError("fit_scales needs at least one scale set and one mask threshold")
    sets = training_photos(split, datasets, data, max_photos)
    rows = []
    with YoloSegModel(model_path, confidence=floor, mask_threshold=min(thresholds), keep_probability=True) as model:
        for scales in scale_sets:
            det = TiledDetector(model, min_confidence=floor, scales=scales)
            counts = {t: {} for t in thresholds}
            for name, photos in sets.items():
                cs = {t: Counts() for t in thresholds}
                for img, truth in photos:
                    # the model runs once; each threshold re-draws the masks
                    passes = det.pass_seen(img, lowest_threshold=min(thresholds))
                    for t in thresholds:
                        cs[t].add(instances_to_mask(det.decode_passes(passes, img.shape[:2], t), img.shape[:2]), truth)
                for t in thresholds:
                    counts[t][name] = cs[t].metrics()
            for t in thresholds:
                per = counts[t]
                obj = float(np.mean([objective(m) for m in per.values()]))
                row = {"scales": list(det.scales), "mask_threshold": t, "objective": round(obj, 4),
                       "train": {n: {"f1": round(m["f1"], 4), "f1_tol2": round(m["f1_tol2"], 4),
                                     "width_error": round(m.get("width_error", 0.0), 4)} for n, m in per.items()}}
                rows.append(row)
                say(f"scales {row['scales']} mask threshold {t:.2f}: "
                    + "; ".join(f"{n} F1 {m['f1']:.4f} / 2-px {m['f1_tol2']:.4f} / width {m['width_error']:+.1%}"
                                for n, m in row["train"].items()) + f"; objective {obj:.4f}")
    best = max(rows, key=lambda r: r["objective"])
    fitted = dict(base.fitted_on or {})
    fitted["scales_fit"] = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                            "split": str(split), "datasets": list(sets), "part": "train",
                            "grid_scales": [list(s) for s in scale_sets], "grid_mask_threshold": thresholds,
                            "train": best["train"], "train_objective": best["objective"]}
    if best["scales"] == [1.0]:     # one pass keeps its own threshold (tools.calibrate_detector fits it)
        return dataclasses.replace(base, scales=[1.0], scales_mask_threshold=None, fitted_on=fitted), rows
    return dataclasses.replace(base, scales=best["scales"], scales_mask_threshold=best["mask_threshold"],
                               fitted_on=fitted), rows
