"""The multi-scale decode's cost against one pass, side by side in one run (vision.multiscale).

    .venv/bin/python -m bench.bench_multiscale [--model package:crack-yolov8n-seg.onnx] [--photos 20]

One core (onnxruntime intra_op_num_threads=1). The same model file decoded in one pass and at its
decode settings' scales, calls interleaved so both see the same machine load, median ms per call:
on photos of both datasets of the split (their training part: speed only) and on 1024 x 1024 px
strip-like mosaics of them (what rover-hfr detects on, tiled). Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from bench.bench_quant import interleaved_ms
from vision.datasplit import labelled_pairs, load_split
from vision.scoring import read_image
from vision.tiling import TiledDetector
from vision.yolo_seg import YoloSegModel


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None, help="ONNX model (default: the shipped float one)")
    ap.add_argument("--split", default="models/split.json")
    ap.add_argument("--photos", type=int, default=20, help="photos per dataset")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    photos = {name: [read_image(i, cv2.IMREAD_COLOR) for i, _ in labelled_pairs(s, "train")[:a.photos]]
              for name, s in load_split(a.split).items()}
    rng = np.random.default_rng(0)
    pool = [p for ps in photos.values() for p in ps]
    mosaics = []
    for _ in range(max(2, a.photos // 5)):
        m = np.zeros((1024, 1024, 3), np.uint8)
        for y in range(0, 1024, 320):
            for x in range(0, 1024, 480):
                p = pool[int(rng.integers(len(pool)))][:320, :480]
                h, w = min(320, 1024 - y, p.shape[0]), min(480, 1024 - x, p.shape[1])
                m[y:y + h, x:x + w] = p[:h, :w]
        mosaics.append(m)
    with YoloSegModel(a.model, threads=1) as model:
        one = TiledDetector(model, scales=[1.0])
        fitted = TiledDetector(model)
        out = {"model": str(model.path), "scales": list(fitted.scales),
               "scales_mask_threshold": fitted.scales_mask_threshold, "one_pass_mask_threshold": model.mask_threshold}
        for name, inputs in list(photos.items()) + [("strip 1024x1024", mosaics)]:
            ms = interleaved_ms({"one pass": one.detect, "fitted scales": fitted.detect}, inputs, a.repeats)
            out[name] = {**ms, "ratio": round(ms["fitted scales"] / ms["one pass"], 2), "inputs": len(inputs)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
