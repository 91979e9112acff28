"""What the bundle's periodic fsync costs the daemon's main loop (the frame writer's thread).

The real BundleWriter writes ``--frames`` 800x600 JPEG frames paced at ``--fps``, with its
periodic fsync of the logs and the frames folder every ``--interval-s``, in the same run two ways:

- now: the fsync on its own thread (``bundle-sync``), as BundleWriter does;
- baseline: the same fsync (``BundleWriter._sync_now``) called inline from the writing thread at
  the same interval, as the writer did before session 12.

Per frame it times ``write_frame`` plus, in the baseline, the inline sync: the time the main loop
loses to the frame. A worn or full SD card's fsync is emulated by adding ``--fsync-delay-ms`` to
each ``os.fsync`` call (0 = this machine's disk as it is).

    .venv/bin/python -m bench.bench_bundle_sync [--frames 150] [--fps 10] [--fsync-delay-ms 0 200]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

import rover.session as session_mod
from drivers.base import Frame
from rover.session import BundleWriter
from vision.camera_model import CameraModel


def _road(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    noise = rng.normal(110, 30, (h // 4, w // 4, 3)).clip(0, 255).astype(np.uint8)
    return cv2.resize(noise, (w, h), interpolation=cv2.INTER_LINEAR)


def _run(root: Path, images: list, fps: float, interval_s: float, inline: bool) -> np.ndarray:
    """Main-loop ms per frame: write_frame, plus the inline sync where ``inline``."""
    w = BundleWriter(root, "bench01", CameraModel.default(800, 600), {"vehicle": {"id": "bench01"}},
                     sync_interval_s=3600.0 if inline else interval_s)
    took = []
    t0 = time.monotonic()
    last_sync = t0
    try:
        for i, img in enumerate(images):
            slot = t0 + i / fps
            time.sleep(max(0.0, slot - time.monotonic()))
            s = time.perf_counter()
            w.write_frame(Frame(seq=i, t_ns=time.monotonic_ns(), image=img, exposure_us=2000, analogue_gain=2.0))
            if inline and time.monotonic() - last_sync >= interval_s:
                last_sync = time.monotonic()
                w._sync_now()
            took.append((time.perf_counter() - s) * 1e3)
    finally:
        w.close("bench over")
    return np.array(took)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--interval-s", type=float, default=1.0)
    ap.add_argument("--fsync-delay-ms", type=float, nargs="+", default=[0.0, 200.0])
    ap.add_argument("--work", type=Path, default=None, help="folder for the bundles (default: a temporary one)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    images = [_road(rng, 800, 600) for _ in range(16)]
    frames = [images[i % len(images)] for i in range(args.frames)]
    real_fsync = os.fsync
    print(f"{args.frames} frames 800x600 at {args.fps:g} fps, fsync every {args.interval_s:g} s")
    print("| fsync delay added | inline (before): median / p99 / max ms | own thread (now): median / p99 / max ms "
          "| max, inline / now |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        for delay_ms in args.fsync_delay_ms:
            def fsync(fd, _d=delay_ms / 1e3):
                if _d:
                    time.sleep(_d)
                real_fsync(fd)
            session_mod.os.fsync = fsync
            try:
                got = {}
                for inline in (True, False):
                    got[inline] = _run(Path(tmp) / f"d{delay_ms:g}_{inline}", frames, args.fps, args.interval_s, inline)
            finally:
                session_mod.os.fsync = real_fsync
            row = [f"{np.median(got[k]):.1f} / {np.percentile(got[k], 99):.1f} / {got[k].max():.1f}" for k in (True, False)]
            print(f"| {delay_ms:g} ms | {row[0]} | {row[1]} | {got[True].max() / got[False].max():.1f}x |")


if __name__ == "__main__":
    main()
