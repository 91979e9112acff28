"""Detector benchmark: accuracy on the held-back CFD split and speed on one core.

    .venv/bin/python -m bench.bench_detect [--data ../shared/data/cfd] [--split models/split.json]

1. rover-eval metrics of ``yolo`` (``--model`` with its decode settings, calibrated floor 0.3,
   tiling) and the ``classical`` baseline on the validation images of models/split.json (never
   trained on), same run, same images; ``--diag-confidence`` adds rows at other floors.
2. Per-image time at the model's input size with onnxruntime intra_op_num_threads=1: the bare
   session run and the full predict (letterbox, NMS, masks), against the classical baseline.
3. False alarms on sound pavement: the same photographs with their cracks painted out
   (drivers.sim.road.remove_crack): images with any detection, flagged pixels per megapixel.
4. Sustained on-board rate: a strip (``--strip-width-px`` wide, real CFD photos side by side,
   1 mm/px) cut into stretches of ``--stretch-px`` columns is fed to a DetectWorker as a 0.5 m/s
   drive would; reports seconds of detection per second of driving (< 1 keeps up).
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from core.config import DetectConfig
from vision.model_files import SHIPPED_MODEL
from vision.datasplit import dataset_for, labelled_pairs
from vision.scoring import evaluate_pairs, read_pair
from vision.segmenters import yolo_segmenter
from vision.classical import classical_mask
from vision.detect_worker import DetectWorker
from vision.tiling import MIN_CONFIDENCE
from vision.types import StripStretch
from vision.yolo_seg import LETTERBOX_FILL, YoloSegModel

ROOT = Path(__file__).resolve().parent.parent


def time_per_image(fn, images: list[np.ndarray], repeats: int) -> float:
    """Median seconds per call over repeats x images (one warm-up call first)."""
    fn(images[0])
    samples = []
    for _ in range(repeats):
        for img in images:
            t0 = time.perf_counter()
            fn(img)
            samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def sustained_rate(model_path: Path, photos: list[np.ndarray], strip_width_px: int, distance_m: float,
                   stretch_px: int, speed_mps: float) -> dict:
    """Feed a DetectWorker stretches at driving pace; returns busy seconds per driving second.

    Strip columns run along travel (as the stitcher's stretches of ``stretch_px`` columns), rows
    across it; the strip is real photos tiled side by side, 1 mm/px.
    """
    n_cols = int(distance_m * 1000)
    rows_needed = strip_width_px // photos[0].shape[0] + 1
    band = np.hstack(photos)
    band = np.hstack([band] * (n_cols // band.shape[1] + 1))[:, :n_cols]
    strip = np.vstack([np.roll(band, 97 * k, axis=1) for k in range(rows_needed)])[:strip_width_px]
    events: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        worker = DetectWorker(DetectConfig(model=model_path, threads=1, queue_size=8), Path(tmp),
                              events.append, lambda msg: None)
        t_start = time.perf_counter()
        for i, u0 in enumerate(range(0, n_cols - stretch_px + 1, stretch_px)):
            img = np.ascontiguousarray(strip[:, u0:u0 + stretch_px])
            st = StripStretch(index=i, u0=u0, v0=0, image=img, valid=np.ones(img.shape[:2], bool),
                              mm_per_px=1.0, pixel_to_run=lambda uv: np.asarray(uv, float) / 1000.0,
                              t_ns=int((u0 + stretch_px) / 1000 / speed_mps * 1e9))
            # hand it over when the vehicle would have driven past its end
            due = t_start + (u0 + stretch_px) / 1000 / speed_mps
            time.sleep(max(0.0, due - time.perf_counter()))
            worker.on_stretch(st)
        drive_s = time.perf_counter() - t_start
        worker.close(timeout_s=600)
        total_s = time.perf_counter() - t_start
        counts = dict(worker.counts)
        from vision.detect_worker import DETECTIONS_FILE
        n_bytes = (Path(tmp) / DETECTIONS_FILE).stat().st_size
    return {"distance_m": distance_m, "strip_px": [strip_width_px, stretch_px], "drive_s": round(drive_s, 2),
            "busy_s": round(counts["busy_s"], 2), "busy_per_drive_s": round(counts["busy_s"] / drive_s, 3),
            "lag_after_stop_s": round(total_s - drive_s, 2), "stretches": counts["stretches"],
            "dropped": counts["dropped"], "instances": counts["instances"],
            "detections_kb_per_m": round(n_bytes / 1024 / distance_m, 1)}


def crack_free_alarms(photos: list[np.ndarray], masks: list[np.ndarray], segmenters: dict) -> dict:
    """False alarms on the photos with their cracks painted out (sound pavement)."""
    from drivers.sim.road import remove_crack
    clean = [remove_crack(img, m) for img, m in zip(photos, masks)]
    mpix = sum(img.shape[0] * img.shape[1] for img in clean) / 1e6
    out = {"images": len(clean)}
    for name, seg in segmenters.items():
        flagged = [int((seg(img) > 0).sum()) for img in clean]
        out[name] = {"images_with_alarm": sum(f > 0 for f in flagged),
                     "alarm_px_per_mp": round(sum(flagged) / mpix, 1)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "cfd")
    ap.add_argument("--split", type=Path, default=ROOT / "models" / "split.json")
    ap.add_argument("--model", default=SHIPPED_MODEL, help="ONNX model file (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--diag-confidence", type=float, nargs="*", default=[],
                    help="also score yolo at these confidence floors (diagnostic)")
    ap.add_argument("--strip-width-px", type=int, default=800, help="0.8 m at 1 mm/px (stitch half_width_m 0.4)")
    ap.add_argument("--distance-m", type=float, default=6.2)
    ap.add_argument("--stretch-px", type=int, default=1024, help="stitch.stretch_px")
    ap.add_argument("--speed-mps", type=float, default=0.5)
    args = ap.parse_args(argv)
    split = dataset_for(args.split, args.data)
    out: dict = {"val_images": len(split.val)}
    pairs = labelled_pairs(split, "val", args.data)
    segmenters = {"yolo": yolo_segmenter(args.model, MIN_CONFIDENCE), "classical": classical_mask}
    for name, seg in segmenters.items():
        r = evaluate_pairs(pairs, seg)
        out[name] = {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}
        print(f"{name:9s} exact F1 {r['f1']:.3f} IoU {r['iou']:.3f} | 2-px F1 {r['f1_tol2']:.3f} "
              f"IoU {r['iou_tol2']:.3f} | {r['images'] / r['seconds']:.1f} img/s")
    for conf in args.diag_confidence:
        # diagnostic only: the on-board floor is DetectConfig.confidence (0.3)
        segmenters[f"yolo@{conf:g}"] = yolo_segmenter(args.model, conf)
        r = evaluate_pairs(pairs, segmenters[f"yolo@{conf:g}"])
        out[f"yolo@{conf:g}"] = {k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}
        print(f"yolo@{conf:<4g} exact F1 {r['f1']:.3f} IoU {r['iou']:.3f} | 2-px F1 {r['f1_tol2']:.3f} "
              f"IoU {r['iou_tol2']:.3f} (diagnostic confidence floor)")
    photos, masks = (list(x) for x in zip(*(read_pair(i, m) for i, m in pairs)))
    out["crack_free"] = crack_free_alarms(photos, masks, segmenters)
    print(f"crack-free pavement: {json.dumps(out['crack_free'])}")
    model = YoloSegModel(args.model, threads=1)
    blank = np.full((model.input_h, model.input_w, 3), LETTERBOX_FILL, np.uint8)
    t_session = time_per_image(lambda img: model._run(img), [blank], args.repeats * 8)
    t_predict = time_per_image(model.predict, photos, args.repeats)
    # what the on-board worker runs: predict keeping the mask probability for the bundle
    soft = YoloSegModel(args.model, threads=1, keep_probability=True)
    t_soft = time_per_image(soft.predict, photos, args.repeats)
    soft.close()
    t_classical = time_per_image(classical_mask, photos, args.repeats)
    out["speed_1core"] = {"input": f"{model.input_w}x{model.input_h}", "session_ms": round(t_session * 1e3, 1),
                          "predict_ms": round(t_predict * 1e3, 1), "classical_ms": round(t_classical * 1e3, 1),
                          "predict_with_probability_ms": round(t_soft * 1e3, 1),
                          "probability_over_predict": round(t_soft / t_predict, 3),
                          "predict_over_classical": round(t_predict / t_classical, 1)}
    print(f"one core: session {t_session * 1e3:.1f} ms, predict {t_predict * 1e3:.1f} ms per 480x320 photo, "
          f"classical {t_classical * 1e3:.1f} ms ({t_predict / t_classical:.1f}x)")
    out["onboard"] = sustained_rate(args.model, photos[:6], args.strip_width_px, args.distance_m,
                                    args.stretch_px, args.speed_mps)
    print(f"on board: {json.dumps(out['onboard'])}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
