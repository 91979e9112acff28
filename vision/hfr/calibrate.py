"""Fit the HFR's parameters on the TRAINING photos only (the library behind tools.calibrate_hfr).

A grid search over the morphology's k1 (dilation) and k2 (erosion) and, where asked, the entropy
feedback, ridge growth, protection, seed area and boundary snap, with the entropy feedback active
exactly as at run time. Everything that does not depend on the grid (stage 1 seeds, windows,
membership) is computed once per photo (once per seed area). The held-back validation photos
named in the split are never read.

The objective is computed per dataset and averaged, so a set of wide cracks does not drown one of
thin cracks by its pixel count: per set the mean of exact F1 and 2-px F1, less
``width_weight`` x |width error| (the set's mean width, area over centreline length, predicted
against labelled, as vision.scoring reports it). Width decides a crack's severity and sealing
band, and F1 alone does not see a mask drawn half the crack's width: the detector's decode fit
weighs it the same way (vision.detector_calibration, weight 0.5). ``width_weight`` 0 is the
objective before session 14.

``coarse-truth`` seeds (a coarse detector simulated from the training labels: dilated, pieces cut
out, dark texture blobs added) exist for when no model has been trained yet; the written file
says which seeds it was calibrated with.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import yaml

from core.configschema import to_dict
from core.errors import ConfigError, RoverError
from vision import metrics as M
from vision.hfr.refine import HfrConfig, analyse, condition
from vision.scoring import MeanWidth


def training_stems(split_path: Path, data: Path | None = None) -> list[str]:
    """The training stems of the dataset of ``split_path`` whose folder is ``data`` (vision.datasplit)."""
    from vision.datasplit import dataset_for, load_split
    split = dataset_for(split_path, data) if data is not None else next(iter(load_split(split_path).values()))
    if not split.train:
        raise ConfigError(f"{split_path}: no training photos for {split.name}")
    return [Path(s).stem for s in split.train]     # first-format files may name files, not stems


def read_pair(data: Path, stem: str) -> tuple[np.ndarray, np.ndarray]:
    """The photo ``stem`` of the dataset folder ``data`` and its label (vision.scoring.read_pair)."""
    from vision.scoring import read_pair as read_labelled
    imgs = sorted((data / "images").glob(stem + ".*"))
    if not imgs:
        raise ConfigError(f"{data / 'images'}: no image named {stem}")
    try:
        return read_labelled(imgs[0], data / "masks" / f"{stem}.png")
    except RoverError as e:
        raise ConfigError(f"{data}: unreadable image or mask for {stem}: {e}") from e


def coarse_truth_seed(img: np.ndarray, truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A stand-in for a coarse detector: fat, with omissions and noise blobs."""
    seed = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    seed = cv2.GaussianBlur(seed.astype(np.float32), (0, 0), 2) > 0.4
    ys, xs = np.nonzero(truth)
    for _ in range(3):
        if ys.size:
            i = rng.integers(ys.size)
            seed[max(ys[i] - 15, 0):ys[i] + 15, max(xs[i] - 15, 0):xs[i] + 15] = False
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    dark = g.astype(np.int16) < cv2.medianBlur(g, 21).astype(np.int16) - 12
    h, w = g.shape
    for _ in range(3):
        y, x = int(rng.integers(8, max(h - 8, 9))), int(rng.integers(12, max(w - 12, 13)))
        seed[y - 8:y + 8, x - 12:x + 12] |= cv2.dilate(dark[y - 8:y + 8, x - 12:x + 12].astype(np.uint8),
                                                       np.ones((3, 3), np.uint8)) > 0
    return seed


def seed_function(kind: str, params=None, model=None):
    """``(img, truth) -> (bool seed, mask probability or None)`` for the named seeds (``params``:
    stage 1's SeedParams, default the shipped file's; ``model``: the YOLO seeds' ONNX file, default
    the shipped one)."""
    if kind == "coarse-truth":
        rng = np.random.default_rng(0)
        return lambda img, truth: (coarse_truth_seed(img, truth, rng), None)
    from vision.refine_variants import seed_detector, split_seeds
    det = seed_detector(kind, params, model)
    return lambda img, truth: split_seeds(det(img))


def calibrate(data: Path, stems: list[str], seeds: str, base: HfrConfig,
              k1_grid: list[float], k2_grid: list[float], log=print,
              entropy_grid: list[float] | None = None, ridge_grid: list[float] | None = None,
              protect_grid: list[float] | None = None, seed_area_grid: list[int] | None = None,
              grow_grid: list[int] | None = None, snap_grid: list[float | None] | None = None,
              width_weight: float = 0.0) -> tuple[HfrConfig, dict]:
    """The best (seeds.min_area_px, k1, k2, max_entropy_bits, ridge_min, protect_min, grow_steps,
    boundary snap) of the grid
    on ``stems``; a grid left None is the base file's value alone. The images are read and the
    detector run once; stages 1-3a once per seed area."""
    return calibrate_sets({Path(data).name: [read_pair(data, stem) for stem in stems]}, seeds, base, k1_grid, k2_grid,
                          log, entropy_grid, ridge_grid, protect_grid, seed_area_grid, grow_grid, snap_grid,
                          width_weight=width_weight)


def calibrate_sets(sets: dict[str, list], seeds: str, base: HfrConfig,
                   k1_grid: list[float], k2_grid: list[float], log=print,
                   entropy_grid: list[float] | None = None, ridge_grid: list[float] | None = None,
                   protect_grid: list[float] | None = None, seed_area_grid: list[int] | None = None,
                   grow_grid: list[int] | None = None, snap_grid: list[float | None] | None = None,
                   snap_wide_grid: list[float] | None = None, snap_band_grid: list[int] | None = None,
                   width_weight: float = 0.0, model=None) -> tuple[HfrConfig, dict]:
    """As calibrate, on several sets of (photo, label) pairs: the objective (module docstring) is
    computed per set and averaged. ``snap_grid``: boundary.psi_min values, None = no snap
    (band_px 0); a number snaps a band of the base file's width (at least 1 px), or of each of
    ``snap_band_grid``; ``snap_wide_grid``: boundary.min_half_width_px values (snap only wide cracks);
    ``model``: the detector whose seeds are refined (default the shipped one)."""
    if width_weight < 0:
        raise ConfigError(f"width weight {width_weight}: must be >= 0")
    pairs = [(img, truth, name) for name, ps in sets.items() for img, truth in ps]
    best_cfg, best_info, best_score = None, None, -1.0
    for area in (seed_area_grid or [base.seeds.min_area_px]):
        b = dataclasses.replace(base, seeds=dataclasses.replace(base.seeds, min_area_px=int(area)))
        cfg, info = _calibrate_conditioning(pairs, seeds, b, k1_grid, k2_grid, log, entropy_grid,
                                            ridge_grid, protect_grid, grow_grid, snap_grid, snap_wide_grid, snap_band_grid,
                                            width_weight, model)
        log(f"seeds.min_area_px {area}: best objective {info['objective']}")
        if info["objective"] > best_score:
            best_cfg, best_info, best_score = cfg, info, info["objective"]
    return best_cfg, best_info


def _configured(base: HfrConfig, point: tuple) -> HfrConfig:
    k1, k2, ent, ridge, protect, grow, snap, wide, band = point
    boundary = dataclasses.replace(base.boundary, band_px=0) if snap is None else \
        dataclasses.replace(base.boundary, band_px=max(1, int(band)), psi_min=snap, min_half_width_px=float(wide))
    return dataclasses.replace(base, boundary=boundary, morphology=dataclasses.replace(
        base.morphology, k1=k1, k2=k2, max_entropy_bits=ent, ridge_min=ridge, protect_min=protect, grow_steps=int(grow)))


def _calibrate_conditioning(pairs, seeds: str, base: HfrConfig, k1_grid, k2_grid, log, entropy_grid,
                            ridge_grid, protect_grid, grow_grid=None, snap_grid=None, snap_wide_grid=None,
                            snap_band_grid=None, width_weight: float = 0.0, model=None) -> tuple[HfrConfig, dict]:
    make_seed = seed_function(seeds, base.seeds, model)
    prepared = []
    for img, truth, name in pairs:
        seed, prob = make_seed(img, truth)
        prepared.append((analyse(img, seed, base, prob), truth, name))
    true_by = {}
    for _, truth, name in prepared:
        true_by.setdefault(name, MeanWidth()).add(truth)
    names = sorted({name for _, _, name in pairs})
    mb = base.morphology
    results = []
    base_snap = base.boundary.psi_min if base.boundary.band_px > 0 else None
    wides = snap_wide_grid or [base.boundary.min_half_width_px]
    bands = snap_band_grid or [base.boundary.band_px]
    grid = [(k1, k2, e, r, p, g, b, w, bw) for e in (entropy_grid or [mb.max_entropy_bits])
            for r in (ridge_grid or [mb.ridge_min]) for p in (protect_grid or [mb.protect_min])
            for g in (grow_grid or [mb.grow_steps]) for b in (snap_grid or [base_snap])
            for w in (wides if b is not None else wides[:1]) for bw in (bands if b is not None else bands[:1])
            for k1 in k1_grid for k2 in k2_grid if k2 > k1]
    for point in grid:
        k1, k2, ent, ridge, protect, grow, snap, wide, band = point
        cfg = _configured(base, point)
        exact = {n: M.PixelCounts() for n in names}
        tol = {n: M.PixelCounts() for n in names}
        width = {n: MeanWidth() for n in names}
        for a, truth, name in prepared:
            pred = condition(a, cfg).mask if a is not None else np.zeros_like(truth)
            exact[name] += M.pixel_counts(pred, truth)
            tol[name] += M.pixel_counts(pred, truth, 2)
            width[name].add(pred)
        werr = {n: width[n].error(true_by[n]) for n in names}
        score = float(np.mean([(exact[n].f1 + tol[n].f1) / 2 - width_weight * abs(werr[n]) for n in names]))
        f1 = float(np.mean([exact[n].f1 for n in names]))
        iou = float(np.mean([exact[n].iou for n in names]))
        f1t = float(np.mean([tol[n].f1 for n in names]))
        results.append((score, point, f1, iou, f1t, werr))
        log(f"k1 {k1:.2f} k2 {k2:.2f} entropy {ent:g} bits ridge {ridge:g} protect {protect:g} grow {grow} "
            f"snap {'off' if snap is None else f'{snap} band {max(1, int(band))} from half width {wide:g}'}: "
            + "; ".join(f"{n} F1 {exact[n].f1:.3f} F1@2px {tol[n].f1:.3f} width {werr[n]:+.1%}" for n in names)
            + f"; objective {score:.4f}")
    if not results:
        raise ConfigError("empty (k1, k2) grid: every k2 must exceed some k1")
    score, point, f1, iou, f1t, werr = max(results, key=lambda r: r[0])
    return _configured(base, point), {"objective": round(score, 4), "f1": round(f1, 4), "iou": round(iou, 4), "f1_tol2": round(f1t, 4),
                                      **{f"width_error_{n}": round(werr[n], 4) for n in names}}


def write_calibrated(path: Path, cfg: HfrConfig, info: dict) -> None:
    head = "\n".join(f"# {k}: {v}" for k, v in info.items())
    body = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    Path(path).write_text(f"# HFR parameters calibrated by tools/calibrate_hfr.py on the training split only.\n"
                          f"{head}\n{body}")
