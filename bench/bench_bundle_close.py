"""Cost of closing a long run's bundle on the daemon's main loop (issue 15, item 5).

Writes ``--frames`` JPEG frames (``--width`` x ``--height``, a textured road-like image at
the daemon's quality 92) with the real BundleWriter, then times in the same run:

- ``close()``: the writer's close with the hashes taken as frames were written (now);
- baseline: ``write_manifest`` without them, which reads and hashes every file again, as
  ``close()`` did before. The page cache is dropped for every frame first
  (posix_fadvise DONTNEED after fsync), so it reads from the disk as a Pi does from SD.

Also reports the per-frame cost that hashing adds to ``write_frame`` (sha256 of the
encoded bytes), measured on the same frames.

    .venv/bin/python -m bench.bench_bundle_close [--frames 36000] [--width 800 --height 600]
"""
from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from drivers.base import Frame
from core.bundle import write_manifest
from rover.bundle_check import check_bundle
from rover.session import BundleWriter
from vision.camera_model import CameraModel


def _images(w: int, h: int, n: int = 16) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        base = rng.normal(110, 18, (h // 4, w // 4, 3)).clip(0, 255).astype(np.uint8)
        img = cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR)
        img = cv2.add(img, rng.integers(0, 12, (h, w, 3), dtype=np.uint8))     # asphalt grain
        out.append(img)
    return out


def _drop_cache(root: Path) -> None:
    for p in root.rglob("*"):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=36000, help="frames in the run (1 h at 10 fps = 36000)")
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--dir", default=None, help="where to write (default: a temporary folder)")
    args = ap.parse_args()
    imgs = _images(args.width, args.height)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        w = BundleWriter(Path(tmp), "bench", CameraModel.default(args.width, args.height), {"bench": True})
        t0 = time.perf_counter()
        for i in range(args.frames):
            w.write_frame(Frame(seq=i, t_ns=i * 100_000_000, image=imgs[i % len(imgs)], exposure_us=2000,
                                analogue_gain=2.0))
        write_s = time.perf_counter() - t0
        mb = w.frame_bytes / 1e6
        t0 = time.perf_counter()
        man = w.close("bench")
        close_s = time.perf_counter() - t0
        assert man["counts"]["frames"] == args.frames
        _drop_cache(w.path)
        t0 = time.perf_counter()
        write_manifest(w.path, {"bench": "baseline"})
        baseline_s = time.perf_counter() - t0
        problems = check_bundle(w.path)
        assert not problems, problems[:3]
        jpgs = [cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes() for im in imgs]
        reps = 200
        t0 = time.perf_counter()
        for k in range(reps):
            hashlib.sha256(jpgs[k % len(jpgs)]).hexdigest()
        hash_ms = (time.perf_counter() - t0) / reps * 1e3
    print(f"frames={args.frames} size={args.width}x{args.height} frame_mb_total={mb:.0f} "
          f"write_ms_per_frame={write_s / args.frames * 1e3:.2f}")
    print(f"close_s={close_s:.3f} baseline_rehash_s={baseline_s:.3f} ratio={baseline_s / close_s:.0f}x "
          f"hash_ms_per_frame={hash_ms:.3f}")


if __name__ == "__main__":
    main()
