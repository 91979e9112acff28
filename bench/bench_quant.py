"""INT8 against float, side by side in one run: speed on one core and accuracy on the validation photos.

    .venv/bin/python -m bench.bench_quant [--float package:crack-yolov8n-seg.onnx] \\
        [--int8 package:crack-yolov8n-seg.int8.onnx] [--split models/split.json]

1. Speed: onnxruntime with intra_op_num_threads=1, the bare session on a letterboxed photo,
   float and INT8 calls interleaved (so both see the same machine load), median of each;
   and the full predict (letterbox, decode, masks) on real photos the same way.
2. Accuracy: the ``yolo`` segmenter of each file (its decode settings in one pass, floor 0.3) on the
   validation photos of every dataset of the split, and the mean-width error.
The issue's rule: ship the INT8 file when it is >= 1.8x faster and loses <= 0.01 F1 on every set.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import cv2

from vision.datasplit import labelled_pairs, load_split
from vision.model_files import SHIPPED_INT8_MODEL, SHIPPED_MODEL
from vision.scoring import evaluate_pairs, read_image
from vision.segmenters import yolo_segmenter
from vision.yolo_seg import YoloSegModel


def interleaved_ms(fns: dict, inputs: list, repeats: int) -> dict[str, float]:
    """Median ms per call of each fn, calls interleaved fn by fn over the inputs."""
    for fn in fns.values():
        fn(inputs[0])
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for x in inputs:
            for k, fn in fns.items():
                t0 = time.perf_counter()
                fn(x)
                samples[k].append(time.perf_counter() - t0)
    return {k: round(statistics.median(v) * 1e3, 2) for k, v in samples.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--float", dest="float_model", default=SHIPPED_MODEL)
    ap.add_argument("--int8", dest="int8_model", default=SHIPPED_INT8_MODEL)
    ap.add_argument("--split", default="models/split.json")
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--skip-accuracy", action="store_true")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    models = {"float": YoloSegModel(a.float_model, threads=1), "int8": YoloSegModel(a.int8_model, threads=1)}
    splits = load_split(a.split)
    photos = [read_image(p, cv2.IMREAD_COLOR) for s in splits.values() for p, _ in labelled_pairs(s, "val")[:4]]
    blobs = [models["float"].letterbox(p)[0] for p in photos]
    session = interleaved_ms({k: m._run for k, m in models.items()}, blobs, a.repeats)
    predict = interleaved_ms({k: m.predict for k, m in models.items()}, photos, max(1, a.repeats // 2))
    out: dict = {"speed_1core": {"session_ms": session, "predict_ms": predict,
                                 "session_speedup": round(session["float"] / session["int8"], 2),
                                 "predict_speedup": round(predict["float"] / predict["int8"], 2)}}
    print(f"one core, session: float {session['float']} ms, int8 {session['int8']} ms "
          f"({out['speed_1core']['session_speedup']}x); predict: float {predict['float']} ms, int8 "
          f"{predict['int8']} ms ({out['speed_1core']['predict_speedup']}x)")
    for m in models.values():
        m.close()
    if not a.skip_accuracy:
        for name, split in splits.items():
            pairs = labelled_pairs(split, "val")
            row = {}
            for kind, path in (("float", a.float_model), ("int8", a.int8_model)):
                # one pass for both: the Pi's decode (detect.multiscale false), the model against the model
                r = evaluate_pairs(pairs, yolo_segmenter(path, scales=[1.0]))
                row[kind] = {k: round(r[k], 4) for k in ("f1", "f1_tol2", "width_error") if k in r}
            row["f1_loss"] = round(row["float"]["f1"] - row["int8"]["f1"], 4)
            out[name] = row
            print(f"{name} ({len(pairs)} val photos): float F1 {row['float']['f1']:.3f} / 2-px "
                  f"{row['float']['f1_tol2']:.3f}, int8 F1 {row['int8']['f1']:.3f} / 2-px "
                  f"{row['int8']['f1_tol2']:.3f} (loss {row['f1_loss']:+.3f})")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
