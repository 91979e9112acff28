"""Calibrate the HFR thresholds k1 (dilation) and k2 (erosion) on the TRAINING split only.

    python -m tools.calibrate_hfr --data ../shared/data/cfd --split models/split.json \\
        --seeds yolo --out vision/hfr/calibrated.yaml

A grid search over (k1, k2), k2 > k1, with the entropy feedback active exactly as at run
time (it may raise k2 on a chaotic image). The objective is the mean of exact F1 and
2-pixel F1 of the full pipeline, over the training images pooled. Everything that does
not depend on k1, k2 (windows, membership) is computed once per image. The held-back
validation images named in the split are never read.

``--seeds coarse-truth`` (a coarse detector simulated from the training labels: dilated,
pieces cut out, dark texture blobs added) exists for when no model has been trained yet;
the shipped file says which seeds it was calibrated with.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from core.configschema import to_dict
from core.errors import ConfigError, RoverError
from vision import metrics as M
from vision.hfr.refine import CALIBRATED, HfrConfig, analyse, condition, load_hfr_config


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


def seed_function(kind: str, params=None):
    """``(img, truth) -> (bool seed, mask probability or None)`` for the named seeds (``params``:
    stage 1's SeedParams, default the shipped file's)."""
    if kind == "coarse-truth":
        rng = np.random.default_rng(0)
        return lambda img, truth: (coarse_truth_seed(img, truth, rng), None)
    from vision.refine_variants import seed_detector, split_seeds
    det = seed_detector(kind, params)
    return lambda img, truth: split_seeds(det(img))


def calibrate(data: Path, stems: list[str], seeds: str, base: HfrConfig,
              k1_grid: list[float], k2_grid: list[float], log=print,
              entropy_grid: list[float] | None = None, ridge_grid: list[float] | None = None,
              protect_grid: list[float] | None = None, seed_area_grid: list[int] | None = None,
              grow_grid: list[int] | None = None, snap_grid: list[float | None] | None = None
              ) -> tuple[HfrConfig, dict]:
    """The best (seeds.min_area_px, k1, k2, max_entropy_bits, ridge_min, protect_min, grow_steps,
    boundary snap) of the grid
    on ``stems``; a grid left None is the base file's value alone. The images are read and the
    detector run once; stages 1-3a once per seed area."""
    return calibrate_sets({str(data): [read_pair(data, stem) for stem in stems]}, seeds, base, k1_grid, k2_grid,
                          log, entropy_grid, ridge_grid, protect_grid, seed_area_grid, grow_grid, snap_grid)


def calibrate_sets(sets: dict[str, list], seeds: str, base: HfrConfig,
                   k1_grid: list[float], k2_grid: list[float], log=print,
                   entropy_grid: list[float] | None = None, ridge_grid: list[float] | None = None,
                   protect_grid: list[float] | None = None, seed_area_grid: list[int] | None = None,
                   grow_grid: list[int] | None = None, snap_grid: list[float | None] | None = None,
                   snap_wide_grid: list[float] | None = None, snap_band_grid: list[int] | None = None
                   ) -> tuple[HfrConfig, dict]:
    """As calibrate, on several sets of (photo, label) pairs: the objective (mean of exact and
    2-px F1) is computed per set and averaged, so a set of wide cracks does not drown one of
    thin cracks by its pixel count. ``snap_grid``: boundary.psi_min values, None = no snap
    (band_px 0); a number snaps a band of the base file's width (at least 1 px), or of each of
    ``snap_band_grid``; ``snap_wide_grid``: boundary.min_half_width_px values (snap only wide cracks)."""
    pairs = [(img, truth, name) for name, ps in sets.items() for img, truth in ps]
    best_cfg, best_info, best_score = None, None, -1.0
    for area in (seed_area_grid or [base.seeds.min_area_px]):
        b = dataclasses.replace(base, seeds=dataclasses.replace(base.seeds, min_area_px=int(area)))
        cfg, info = _calibrate_conditioning(pairs, seeds, b, k1_grid, k2_grid, log, entropy_grid,
                                            ridge_grid, protect_grid, grow_grid, snap_grid, snap_wide_grid, snap_band_grid)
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
                            snap_band_grid=None) -> tuple[HfrConfig, dict]:
    make_seed = seed_function(seeds, base.seeds)
    prepared = []
    for img, truth, name in pairs:
        seed, prob = make_seed(img, truth)
        prepared.append((analyse(img, seed, base, prob), truth, name))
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
        for a, truth, name in prepared:
            pred = condition(a, cfg).mask if a is not None else np.zeros_like(truth)
            exact[name] += M.pixel_counts(pred, truth)
            tol[name] += M.pixel_counts(pred, truth, 2)
        score = float(np.mean([(exact[n].f1 + tol[n].f1) / 2 for n in names]))
        f1 = float(np.mean([exact[n].f1 for n in names]))
        iou = float(np.mean([exact[n].iou for n in names]))
        f1t = float(np.mean([tol[n].f1 for n in names]))
        results.append((score, point, f1, iou, f1t))
        log(f"k1 {k1:.2f} k2 {k2:.2f} entropy {ent:g} bits ridge {ridge:g} protect {protect:g} grow {grow} "
            f"snap {'off' if snap is None else f'{snap} band {max(1, int(band))} from half width {wide:g}'}: "
            + "; ".join(f"{n} F1 {exact[n].f1:.3f} F1@2px {tol[n].f1:.3f}" for n in names)
            + f"; objective {score:.4f}")
    if not results:
        raise ConfigError("empty (k1, k2) grid: every k2 must exceed some k1")
    score, point, f1, iou, f1t = max(results, key=lambda r: r[0])
    return _configured(base, point), {"objective": round(score, 4), "f1": round(f1, 4), "iou": round(iou, 4), "f1_tol2": round(f1t, 4)}


def write_calibrated(path: Path, cfg: HfrConfig, info: dict) -> None:
    head = "\n".join(f"# {k}: {v}" for k, v in info.items())
    body = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    Path(path).write_text(f"# HFR parameters calibrated by tools/calibrate_hfr.py on the training split only.\n"
                          f"{head}\n{body}")


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError as e:
        raise ConfigError(f"bad number list {text!r}") from e


def _snaps(text: str) -> list[float | None]:
    return [None if v.strip() == "off" else _floats(v)[0] for v in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="calibrate_hfr", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=None,
                    help="one dataset's folder (default: every dataset of the split, from its source)")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"), help="JSON with a 'train' list")
    ap.add_argument("--seeds", default="yolo", choices=("yolo", "classical", "coarse-truth"))
    ap.add_argument("--k1", default="0.2,0.3,0.4,0.5,0.6")
    ap.add_argument("--k2", default="0.45,0.55,0.65,0.75,0.85")
    ap.add_argument("--max-entropy", default=None,
                    help="grid of the entropy feedback's max_entropy_bits (default: the base file's value)")
    ap.add_argument("--seed-min-area", default=None, help="grid of seeds.min_area_px (default: the base file's)")
    ap.add_argument("--ridge-min", default=None, help="grid of morphology.ridge_min (default: the base file's)")
    ap.add_argument("--protect-min", default=None, help="grid of morphology.protect_min (default: the base file's)")
    ap.add_argument("--grow-steps", default=None, help="grid of morphology.grow_steps (0 = no growth; default: the base file's)")
    ap.add_argument("--snap", default=None,
                    help="grid of boundary.psi_min, 'off' = no boundary snap (default: the base file's), e.g. off,0.3,0.5")
    ap.add_argument("--snap-wide", default=None,
                    help="grid of boundary.min_half_width_px: snap only cracks this wide (default: the base file's), e.g. 0,2,3")
    ap.add_argument("--snap-band", default=None, help="grid of boundary.band_px for the snap (default: the base file's, at least 1)")
    ap.add_argument("--base", type=Path, default=None, help="other parameters (default: the shipped file)")
    ap.add_argument("--out", type=Path, default=CALIBRATED)
    a = ap.parse_args(argv)
    try:
        from vision.datasplit import labelled_pairs, load_split
        from vision.scoring import read_pair as read_labelled
        if a.data is not None:
            stems = training_stems(a.split, a.data)
            sets = {a.data.name: [read_pair(a.data, stem) for stem in stems]}
        else:      # every dataset of the split, from its own folder
            sets = {name: [read_labelled(i, m) for i, m in labelled_pairs(s, "train")]
                    for name, s in load_split(a.split).items()}
        n_train = {name: len(ps) for name, ps in sets.items()}
        base = load_hfr_config(a.base)
        t0 = time.perf_counter()
        best, scores = calibrate_sets(sets, a.seeds, base, _floats(a.k1), _floats(a.k2),
                                 entropy_grid=_floats(a.max_entropy) if a.max_entropy else None,
                                 ridge_grid=_floats(a.ridge_min) if a.ridge_min else None,
                                 protect_grid=_floats(a.protect_min) if a.protect_min else None,
                                 seed_area_grid=[int(v) for v in _floats(a.seed_min_area)] if a.seed_min_area else None,
                                 grow_grid=[int(v) for v in _floats(a.grow_steps)] if a.grow_steps else None,
                                 snap_grid=_snaps(a.snap) if a.snap else None,
                                 snap_wide_grid=_floats(a.snap_wide) if a.snap_wide else None,
                                 snap_band_grid=[int(v) for v in _floats(a.snap_band)] if a.snap_band else None)
        info = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "data": str(a.data or "every dataset of the split"),
                "split": str(a.split), "training_images": n_train, "seeds": a.seeds,
                "grid_k1": a.k1, "grid_k2": a.k2,
                "grid_max_entropy_bits": a.max_entropy or base.morphology.max_entropy_bits,
                "grid_seed_min_area_px": a.seed_min_area or base.seeds.min_area_px,
                "grid_ridge_min": a.ridge_min or base.morphology.ridge_min,
                "grid_protect_min": a.protect_min or base.morphology.protect_min,
                "grid_grow_steps": a.grow_steps or base.morphology.grow_steps,
                "grid_snap": a.snap or (base.boundary.psi_min if base.boundary.band_px else "off"),
                "grid_snap_wide": a.snap_wide or base.boundary.min_half_width_px, "grid_snap_band": a.snap_band or base.boundary.band_px,
                "objective": "mean of exact F1 and 2-px F1, pooled per dataset, averaged over datasets",
                **{f"train_{k}": v for k, v in scores.items()}, "seconds": round(time.perf_counter() - t0, 1)}
        write_calibrated(a.out, best, info)
    except (RoverError, KeyError) as e:
        print(f"calibrate_hfr: error: {e}", file=sys.stderr)
        return 1
    m = best.morphology
    print(f"calibrate_hfr: seeds.min_area_px {best.seeds.min_area_px} k1 {m.k1} k2 {m.k2} max_entropy_bits {m.max_entropy_bits} ridge_min {m.ridge_min} "
          f"protect_min {m.protect_min} grow_steps {m.grow_steps} snap "
          f"{best.boundary.psi_min if best.boundary.band_px else 'off'} band {best.boundary.band_px} "
          f"from half width {best.boundary.min_half_width_px:g} {scores} -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
