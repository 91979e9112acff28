"""Calibrate the HFR's parameters on the TRAINING split only (vision.hfr.calibrate).

    python -m tools.calibrate_hfr --data ../shared/data/cfd --split models/split.json \\
        --seeds yolo --out vision/hfr/calibrated.yaml [--width-weight 0.5]

A grid search over (k1, k2), k2 > k1, and the other grids asked for; the objective per dataset is
the mean of exact F1 and 2-pixel F1 less ``--width-weight`` x |width error|, averaged over the
datasets. The held-back validation images named in the split are never read. ``--seeds
coarse-truth`` (a coarse detector simulated from the training labels) exists for when no model has
been trained yet; the written file says which seeds it was calibrated with.
"""
from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
from pathlib import Path

from core.errors import ConfigError, RoverError
from vision.hfr.calibrate import calibrate, calibrate_sets, read_pair, training_stems, write_calibrated
from vision.hfr.refine import CALIBRATED, load_hfr_config

__all__ = ["calibrate", "calibrate_sets", "main"]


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
    ap.add_argument("--width-weight", type=float, default=0.0,
                    help="weight of each dataset's |mean width error| in the objective (0 = F1 alone, as before session 14)")
    ap.add_argument("--base", type=Path, default=None, help="other parameters (default: the shipped file)")
    ap.add_argument("--model", type=Path, default=None,
                    help="the detector ONNX file of --seeds yolo, with its decode settings (default: the shipped one)")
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
                                 snap_band_grid=[int(v) for v in _floats(a.snap_band)] if a.snap_band else None,
                                 width_weight=a.width_weight, model=a.model)
        info = {"date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "data": str(a.data or "every dataset of the split"),
                "split": str(a.split), "training_images": n_train, "seeds": a.seeds,
                **({"model": str(a.model)} if a.model is not None else {}),
                "grid_k1": a.k1, "grid_k2": a.k2,
                "grid_max_entropy_bits": a.max_entropy or base.morphology.max_entropy_bits,
                "grid_seed_min_area_px": a.seed_min_area or base.seeds.min_area_px,
                "grid_ridge_min": a.ridge_min or base.morphology.ridge_min,
                "grid_protect_min": a.protect_min or base.morphology.protect_min,
                "grid_grow_steps": a.grow_steps or base.morphology.grow_steps,
                "grid_snap": a.snap or (base.boundary.psi_min if base.boundary.band_px else "off"),
                "grid_snap_wide": a.snap_wide or base.boundary.min_half_width_px, "grid_snap_band": a.snap_band or base.boundary.band_px,
                "objective": "mean of exact F1 and 2-px F1, pooled per dataset, averaged over datasets"
                + (f", less {a.width_weight:g} x |width error| per dataset" if a.width_weight else ""),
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
