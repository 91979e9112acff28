"""HFR benchmark: accuracy of the variants on held-back photographs, refinement speed
against YOLO inference in the same run, and a simulated run measured against its truth.

    .venv/bin/python -m bench.bench_hfr --data ../shared/data/cfd --split models/split.json [--sim 6]

Seeds come from the shipped YOLO model (``--seeds yolo``, the default) or, when no model
exists yet, from a coarse detector simulated from the labels (``--seeds coarse-truth``,
then there is no YOLO timing). Refinement time excludes the seed detector; both are
measured per megapixel on the same images in the same process, one thread each.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vision import metrics as M
from vision.hfr.refine import load_hfr_config, analyse, condition
from vision.scoring import MeanWidth

STAGES = {"yolo+dilation": "dilation", "yolo+erosion": "erosion", "yolo+hfr": "full"}


def val_stems(split: Path, data: Path | None = None) -> list[str]:
    from vision.datasplit import dataset_for, load_split
    ds = dataset_for(split, data) if data is not None else next(iter(load_split(split).values()))
    return list(ds.val)


def fragments_per_crack(pred: np.ndarray, truth: np.ndarray) -> list[int]:
    """For each labelled crack (8-connected piece of the label), how many predicted pieces reach
    within 2 px of it: 1 is a crack found whole, more is a crack found broken (0: missed)."""
    n_true, true_lab = cv2.connectedComponents(truth.astype(np.uint8), connectivity=8)
    n_pred, pred_lab = cv2.connectedComponents(pred.astype(np.uint8), connectivity=8)
    out = []
    for i in range(1, n_true):
        near = M.within_px(true_lab == i, 2.0)
        out.append(len(set(np.unique(pred_lab[near]).tolist()) - {0}))
    return out


def yolo_seed_function(confidence: float, params, model=None):
    """``(img, truth) -> (detector mask, seed mask, probability)`` from the shipped model at the
    floor ``confidence``: its plain output (the ``yolo`` row) and stage 1 as rover-hfr makes it."""
    import dataclasses
    from vision.segmenters import yolo_detector
    from vision.hfr.seeds import seeds_from_detections
    from vision.yolo_seg import instances_to_mask
    det = yolo_detector(model, confidence=confidence, keep_probability=True)
    params = dataclasses.replace(params, min_confidence=confidence)

    def seeds(img, truth):
        found = det.detect(img)
        sw = seeds_from_detections(found, img.shape[:2], params)
        return instances_to_mask(found, img.shape[:2]) > 0, sw.mask, sw.probability
    return seeds


def photo_accuracy(data: Path, stems: list[str], seeds: str, cfg, yolo_confidence: float | None = None,
                   model=None) -> dict:
    from vision.hfr.calibrate import read_pair, seed_function
    if seeds == "yolo":
        make_seed = yolo_seed_function(yolo_confidence or cfg.seeds.min_confidence, cfg.seeds, model)
    else:
        plain = seed_function(seeds)
        make_seed = lambda img, truth: (lambda s, p: (s, s, p))(*plain(img, truth))
    classical = None
    try:
        from vision.refine_variants import base_detector
        classical = base_detector("classical")
    except (ImportError, KeyError) as e:
        print(f"(no classical detector: hfr-only skipped: {e})", file=sys.stderr)
    names = ["yolo", *STAGES, "yolo+hfr (masks only)"] + (["hfr-only"] if classical else [])
    counts = {n: [M.PixelCounts(), M.PixelCounts(), [], {}] for n in names}
    width = {n: (MeanWidth(), MeanWidth()) for n in names}      # predicted, labelled
    frags = {n: [] for n in names}
    per_image = {n: [] for n in names}        # exact counts per photo, for the paired bootstrap
    yolo = None
    if seeds != "yolo":
        try:   # YOLO inference is timed on the same images even when it does not seed
            from vision.refine_variants import base_detector
            yolo = base_detector("yolo")
        except Exception as e:  # noqa: BLE001 - a missing model only removes the timing
            print(f"(no YOLO timing: {e})", file=sys.stderr)
    t_seed = t_refine = t_yolo = 0.0
    mpix = 0.0
    for stem in stems:
        img, truth = read_pair(data, stem)
        mpix += img.shape[0] * img.shape[1] / 1e6
        t0 = time.perf_counter()
        detected, seed, prob = make_seed(img, truth)
        t_seed += time.perf_counter() - t0
        if yolo is not None:
            t0 = time.perf_counter()
            yolo(img)
            t_yolo += time.perf_counter() - t0
        t0 = time.perf_counter()
        a = analyse(img, seed, cfg, prob)
        full = condition(a, cfg, "full").mask if a is not None else np.zeros_like(truth)
        t_refine += time.perf_counter() - t0
        preds = {"yolo": detected, "yolo+hfr": full}
        for n in ("yolo+dilation", "yolo+erosion"):
            preds[n] = condition(a, cfg, STAGES[n]).mask if a is not None else np.zeros_like(truth)
        # bundles recorded before the on-board worker stored the probability: masks only
        am = analyse(img, seed, cfg) if prob is not None else a
        preds["yolo+hfr (masks only)"] = condition(am, cfg, "full").mask if am is not None else np.zeros_like(truth)
        if classical:
            cs = np.asarray(classical(img)) > 0
            ca = analyse(img, cs, cfg)
            preds["hfr-only"] = condition(ca, cfg, "full").mask if ca is not None else np.zeros_like(truth)
        for n, p in preds.items():
            c = counts[n]
            per_image[n].append(M.pixel_counts(p, truth))
            c[0] += per_image[n][-1]
            c[1] += M.pixel_counts(p, truth, 2)
            c[2].append(M.cl_dice(p, truth))
            st = M.detection_state(p, truth)
            c[3][st] = c[3].get(st, 0) + 1
            pb = np.asarray(p) > 0
            pred_w, true_w = width[n]
            pred_w.add(pb)
            true_w.add(truth)
            frags[n] += fragments_per_crack(pb, truth)
    rows = {}
    for n, (e, t, cl, states) in counts.items():
        rows[n] = {"precision": e.precision, "recall": e.recall, "f1": e.f1, "iou": e.iou,
                   "precision_tol2": t.precision, "recall_tol2": t.recall, "f1_tol2": t.f1, "iou_tol2": t.iou,
                   "cldice": float(np.mean(cl)), "states": states}
        pred_w, true_w = width[n]
        if true_w.length_px > 0 and pred_w.length_px > 0:
            rows[n]["width_error"] = pred_w.error(true_w)
        found = [f for f in frags[n] if f > 0]
        rows[n]["fragments_per_found_crack"] = float(np.mean(found)) if found else 0.0
        rows[n]["labelled_cracks_found"] = len(found) / max(len(frags[n]), 1)
    if seeds == "yolo":
        t_yolo = t_seed
    speed = {"images": len(stems), "megapixels": round(mpix, 3),
             "yolo_ms_per_mp": round(1000 * t_yolo / mpix, 1) if t_yolo else None,
             "hfr_ms_per_mp": round(1000 * t_refine / mpix, 1),
             "hfr_over_yolo": round(t_refine / t_yolo, 3) if t_yolo else None}
    return {"variants": rows, "speed": speed,
            "yolo+hfr_minus_yolo": paired_bootstrap(per_image["yolo+hfr"], per_image["yolo"])}


def paired_bootstrap(a: list, b: list, rounds: int = 2000, seed: int = 0) -> dict:
    """Pooled exact F1 and IoU of variant a minus variant b, and their 95 % intervals when the
    photos are resampled with replacement (the same photos for both: a paired bootstrap)."""
    def pooled(counts, idx):
        tot = M.PixelCounts()
        for i in idx:
            tot += counts[i]
        return tot
    n = len(a)
    rng = np.random.default_rng(seed)
    d_f1, d_iou = [], []
    for _ in range(rounds):
        idx = rng.integers(0, n, n)
        pa, pb = pooled(a, idx), pooled(b, idx)
        d_f1.append(pa.f1 - pb.f1)
        d_iou.append(pa.iou - pb.iou)
    full_a, full_b = pooled(a, range(n)), pooled(b, range(n))
    q = lambda v: [round(float(x), 4) for x in np.quantile(v, [0.025, 0.975])]
    return {"f1": round(full_a.f1 - full_b.f1, 4), "f1_95": q(d_f1), "iou": round(full_a.iou - full_b.iou, 4),
            "iou_95": q(d_iou), "share_f1_above": round(float(np.mean(np.array(d_f1) > 0)), 3), "photos": n}


def sim_run(distance_m: float, variant: str, seed_confidence: float | None = None) -> dict:
    """Render a drive, stitch it, run rover-hfr, measure the simulator's crack mask the same way."""
    from drivers.sim.offline import render_bundle
    from drivers.sim.truth import load_truth
    from core.config import load_config
    from vision.backend.pipeline import HfrOptions, run_hfr
    from vision.crack_joining import JoinRule
    from vision.cli import stitch_bundle
    from vision.strip_store import StripStore
    cfg = load_config(None, {"sim": {"road": {"length_m": distance_m + 3}}})
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        b = Path(tmp) / "20261214T060000Z_sim01"
        t0 = time.perf_counter()
        render_bundle(cfg, b, distance_m)
        out["render_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        stitch_bundle(b, progress=False)
        out["stitch_s"] = round(time.perf_counter() - t0, 1)
        from vision.hfr.refine import load_hfr_config
        hcfg = load_hfr_config()
        if seed_confidence is not None:
            hcfg.seeds.min_confidence = seed_confidence
        out["seed_confidence"] = hcfg.seeds.min_confidence
        res = run_hfr(b, HfrOptions(variant=variant, progress=False), hcfg, say=lambda m: print(m, file=sys.stderr))
        out["hfr_s"] = round(res.seconds, 1)
        out["notes"] = res.notes
        met = json.loads((b / "hfr" / "metrics.json").read_text())
        store = StripStore.open(b)
        u0, v0, u1, v1 = store.extent
        xy0, xy1 = store.pixel_to_run(np.array([[u0, v0], [u1, v1]]))
        truth = load_truth(b / "sim")
        x0, x1 = max(xy0[0], truth.x_range_m[0]), min(xy1[0], truth.x_range_m[1])
        _, mask = truth.texture(x0, x1)
        r_mm = truth.meta["resolution_mm"]
        # the strip's lateral band only (the camera does not see the whole road width)
        tv = truth.ground_to_texture_px(np.array([[x0, xy0[1]], [x0, xy1[1]]]), x0)[:, 1]
        band = mask[int(max(tv.min(), 0)):int(min(tv.max(), mask.shape[0]))]
        opts = HfrOptions()
        join = JoinRule(gap_px=opts.join_gap_mm / r_mm, max_angle_deg=opts.join_angle_deg)
        # the truth counted by the same logical-crack rule as rover-hfr's output
        s = M.measure_cracks(band, min_length_px=opts.min_length_mm / r_mm, join=join)
        out["truth"] = {"count": s.count, "total_length_m": round(s.total_length_px * r_mm / 1000, 3),
                        "mean_width_mm": round(s.mean_width_px * r_mm, 2), "max_width_mm": round(s.max_width_px * r_mm, 2)}
        out["hfr"] = {k: met["run"][k] for k in ("count", "count_confirmed", "total_length_m", "total_length_confirmed_m",
                                                 "mean_width_mm", "max_width_mm")}
        out["strip_m"] = round(float(xy1[0] - xy0[0]), 2)
        out["variant"] = variant
        # pixel agreement of the refined mask tiles with the truth mask on the strip grid
        out["pixels"] = strip_pixel_scores(b, store, truth)
    return out


def strip_pixel_scores(b: Path, store, truth) -> dict:
    """Exact and 2-px scores of hfr/tiles against the simulator mask resampled onto each strip tile."""
    exact, tol = M.PixelCounts(), M.PixelCounts()
    T = store.tile_px
    for tu, tv in store.tile_keys:
        p = b / "hfr" / "tiles" / f"u{tu:+05d}_v{tv:+05d}.png"
        pred = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if pred is None:
            continue
        _, valid = store.read_region(tu * T, tv * T, (tu + 1) * T, (tv + 1) * T)
        vv, uu = np.mgrid[tv * T:(tv + 1) * T, tu * T:(tu + 1) * T]
        xy = store.pixel_to_run(np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64))
        x0, x1 = max(xy[:, 0].min() - 0.01, truth.x_range_m[0]), min(xy[:, 0].max() + 0.01, truth.x_range_m[1])
        if x1 <= x0:
            continue
        _, mask = truth.texture(x0, x1)
        tuv = truth.ground_to_texture_px(xy, x0).astype(np.float32).reshape(T, T, 2)
        gt = cv2.remap(mask.astype(np.uint8) * 255, tuv[..., 0], tuv[..., 1], cv2.INTER_LINEAR) > 127
        exact += M.pixel_counts((pred > 0) & valid, gt & valid)
        tol += M.pixel_counts((pred > 0) & valid, gt & valid, 2)
    return {"f1": round(exact.f1, 3), "iou": round(exact.iou, 3), "precision": round(exact.precision, 3),
            "recall": round(exact.recall, 3), "f1_tol2": round(tol.f1, 3)}


def synthetic_strip_bundle(root: Path, length_m: float, width_px: int = 600) -> Path:
    """A bundle whose strip (1 mm/px, 1024 px tiles) carries one winding crack along its length."""
    from tests.hfr_synth import road
    from vision.camera_model import CameraModel
    from vision.strip_store import RunMapping, StripStore
    b = root
    (b / "frames").mkdir(parents=True)
    (b / "frames.csv").write_text("index,t_ns,file\n")
    (b / "speed.csv").write_text("t_ns,speed_mps,distance_m\n")
    CameraModel.default().save(b / "camera.yaml")
    n = int(length_m * 1000)
    with StripStore.create(b, 1.0, 1024) as store:
        store.set_mapping(RunMapping.uniform(1.0, 1.0, n))
        for u0 in range(0, n, 2048):
            w = min(2048, n - u0)
            g = road(width_px, w, seed=u0)
            m = np.zeros((width_px, w), np.uint8)
            xs = np.arange(w)
            ys = (width_px / 2 + 40 * np.sin((xs + u0) / 300.0)).astype(np.int32)
            cv2.polylines(m, [np.stack([xs, ys], 1).reshape(-1, 1, 2)], False, 255, 3)
            g = np.clip(g - 60 * cv2.GaussianBlur(m.astype(np.float32) / 255, (0, 0), 0.6), 0, 255).astype(np.uint8)
            store.write_region(u0, 0, cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), np.ones((width_px, w), bool))
    return b


def memory_runs(lengths_m: list[float]) -> list[dict]:
    """Peak RSS of rover-hfr (a child process) on synthetic strips of growing length."""
    import resource
    import subprocess
    out = []
    for L in lengths_m:
        with tempfile.TemporaryDirectory() as tmp:
            b = synthetic_strip_bundle(Path(tmp) / "run", L)
            code = ("import resource, sys; from tools.hfr import main; rc = main([sys.argv[1], '--quiet', '--variant', 'hfr-only']);"
                    "print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-c", code, str(b)], capture_output=True, text=True, check=True)
            peak = int(r.stdout.split("PEAK_KB")[-1].split()[0])
            met = json.loads((b / "hfr" / "metrics.json").read_text())
            out.append({"length_m": L, "peak_rss_mb": round(peak / 1024, 1), "seconds": round(time.perf_counter() - t0, 1),
                        "tiles": met["tiles"], "cracks": met["run"]["count"], "total_length_m": met["run"]["total_length_m"]})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=None,
                    help="one dataset's folder (default: every dataset of the split, from its source)")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"), help="JSON with a 'val' list")
    ap.add_argument("--seeds", default="yolo", choices=("yolo", "coarse-truth"))
    ap.add_argument("--model", default=None, help="ONNX model of the yolo seeds (default: the shipped one)")
    ap.add_argument("--hfr-config", type=Path, default=None, help="HFR parameters (default: the shipped file)")
    ap.add_argument("--sim", type=float, default=0.0, help="also a simulated drive of this many metres")
    ap.add_argument("--sim-variant", default="yolo+hfr", help="rover-hfr variant on the simulated run")
    ap.add_argument("--sim-seed-confidence", type=float, default=None,
                    help="seed floor (calibrated confidence) on the simulated run (default: the shipped 0.3)")
    ap.add_argument("--memory", default="", help="comma-separated strip lengths (m) for the peak-RSS runs")
    ap.add_argument("--no-photos", action="store_true", help="skip the photograph accuracy part")
    ap.add_argument("--yolo-confidence", type=float, default=None,
                    help="with --seeds yolo: minimum instance confidence (default: the method's 0.3)")
    a = ap.parse_args(argv)
    import onnxruntime  # noqa: F401  (fail early if missing)
    cv2.setNumThreads(1)
    cfg = load_hfr_config(a.hfr_config)
    res = {"seeds": a.seeds, "yolo_confidence": a.yolo_confidence, "k1": cfg.morphology.k1, "k2": cfg.morphology.k2}
    if not a.no_photos:
        from vision.datasplit import load_split
        sets = ({"data": a.data} if a.data is not None else
                {name: Path(s.source) for name, s in load_split(a.split).items()})
        for name, data in sets.items():
            r_set = photo_accuracy(data, val_stems(a.split, data), a.seeds, cfg, a.yolo_confidence, a.model)
            res[name] = r_set
            print(f"## {name} ({data}, {r_set['speed']['images']} validation photos)")
            print("| variant | P | R | F1 | IoU | P@2px | R@2px | F1@2px | IoU@2px | clDice | width err | "
                  "fragments / found crack | found | states |")
            print("| --- " * 14 + "|")
            for n, r in r_set["variants"].items():
                print(f"| {n} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} | {r['iou']:.3f} | "
                      f"{r['precision_tol2']:.3f} | {r['recall_tol2']:.3f} | {r['f1_tol2']:.3f} | {r['iou_tol2']:.3f} | "
                      f"{r['cldice']:.3f} | {r.get('width_error', float('nan')):+.1%} | "
                      f"{r['fragments_per_found_crack']:.2f} | {r['labelled_cracks_found']:.0%} | {r['states']} |")
            print("speed:", r_set["speed"])
            print("yolo+hfr - yolo (paired bootstrap over photos):", r_set["yolo+hfr_minus_yolo"])
    if a.memory:
        res["memory"] = memory_runs([float(v) for v in a.memory.split(",")])
        for row in res["memory"]:
            print("memory:", row)
    if a.sim > 0:
        res["sim"] = sim_run(a.sim, a.sim_variant, a.sim_seed_confidence)
        print("sim:", res["sim"])
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
