"""Rotation error of the stitcher's keyframe-to-keyframe links against the simulator's truth (issue 12).

A chain's lateral error is the integral of its heading error, and its heading is the sum of the
keyframe links' rotations, so the per-link rotation error is the statistic that decides how a
strip drifts sideways; a 12-row table of largest position errors on one road is few independent
samples of it (rows on one road share its texture). For every new keyframe of a conditions
bundle, the link as the chain first registers it (keypoints at ``register_scale``) and the same
pair registered again on the finer keypoints (``fine_keyframe_link``) and the same pair tracked
(``keyframe_link_track_px``: the new keyframe's corners followed into the old one, its keystone
taken out) are all compared with the true heading change between the two frames:

    .venv/bin/python -m bench.bench_link_rotation --work work-tmp/i12s8 [--road-seed 23] [--rows fps10 lane_change]

prints, per row and pooled, the bias and standard deviation in mrad of each. The bundles are the
ones ``bench.bench_stitch --conditions`` renders (the same ``--work`` folder reuses them).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def link_errors(bundle: Path, out: Path, track_px: int = 25) -> np.ndarray:
    """(N, 3) rotation errors (rad) of the N keyframe links: keypoint link, fine link, tracked link
    (``track_px`` window). The chain itself runs as shipped; the tracked link is measured beside it."""
    import cv2
    cv2.setNumThreads(1)
    from drivers.sim.truth import load_truth
    from core.bundle import BundleReader
    from vision.camera_model import CameraModel
    from core.config import RoverConfig
    from vision.cli import odometry_at
    from vision.mount import keystone_free_link
    from vision.register import track
    from vision.stitch import Stitcher
    rd = BundleReader(bundle)
    frames = rd.frames()
    tf = load_truth(bundle / "sim").frames
    heading = {int(t): h for t, h in zip(tf["t_ns"], tf["heading_rad"])}
    t_of = {f.index: f.t_ns for f in frames}
    odo = odometry_at(rd.speed(), np.array([f.t_ns for f in frames]))
    cfg = RoverConfig().vision.stitch
    cfg.fine_keyframe_link = True
    errs = []
    bev: dict[int, np.ndarray] = {}

    def keep_bev(stage, index, img):              # the BEV grays of the keyframe and the new frame
        if stage == "bev":
            bev[index] = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ang = lambda M: math.atan2(M[1, 0], M[0, 0])
    with Stitcher(cfg, CameraModel.load(rd.camera_yaml), out, debug=keep_bev) as st:
        seen = []
        register = st.fine.register

        def spy(new, prev, seed, centre):          # the fine link is seeded by the keypoint link
            r = register(new, prev, seed, centre)
            seen.append((seed, r))
            return r
        st.fine.register = spy
        for k, f in enumerate(frames):
            ref = st._ref.index if st._ref is not None else None
            n = len(seen)
            st.add(f.index, f.t_ns, rd.read_image(f), float(odo[k]))
            if len(seen) > n and ref is not None and seen[-1][1].ok:
                seed, r = seen[-1]
                true = st._gyro_sign * (heading[f.t_ns] - heading[t_of[ref]])
                src, dst = track(bev[f.index], bev[ref], r.rigid, track_px)
                tracked = keystone_free_link(st.mount, src, dst, r.rigid, st.mount_prior)[1] if len(src) >= cfg.min_inliers \
                    else r.rigid
                errs.append((ang(seed) - true, ang(r.rigid) - true, ang(tracked) - true))
            keyframe = st._ref.index if st._ref is not None else None
            for i in [i for i in bev if i not in (f.index, keyframe)]:
                del bev[i]
    return np.array(errs).reshape(-1, 3)


def main(argv=None) -> None:
    from bench.bench_stitch import condition_bundle
    from drivers.sim.conditions import table
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_stitch"))
    ap.add_argument("--length", type=float, default=30.0)
    ap.add_argument("--road-seed", type=int, default=None)
    ap.add_argument("--rows", nargs="+", default=["fps6", "fps10", "lane_change", "low_texture"])
    a = ap.parse_args(argv)
    rows = {c.name: c for c in table(a.length)}
    unknown = sorted(set(a.rows) - set(rows))
    if unknown:
        raise SystemExit(f"--rows: unknown row(s) {unknown}; known: {list(rows)}")
    pooled, out = [], {}
    print("| row | links | keypoint link bias / sd (mrad) | fine link bias / sd (mrad) | tracked link bias / sd (mrad) |\n"
          "|---|---|---|---|---|", flush=True)
    for name in a.rows:
        b = condition_bundle(a.work, a.length, rows[name], road_seed=a.road_seed)
        e = link_errors(b, b.parent / "bench_link_rotation")
        pooled.append(e)
        out[name] = {"links": len(e), "keypoint_bias_mrad": 1e3 * e[:, 0].mean(), "keypoint_sd_mrad": 1e3 * e[:, 0].std(),
                     "fine_bias_mrad": 1e3 * e[:, 1].mean(), "fine_sd_mrad": 1e3 * e[:, 1].std(),
                     "tracked_bias_mrad": 1e3 * e[:, 2].mean(), "tracked_sd_mrad": 1e3 * e[:, 2].std()}
        print(f"| {name} | {len(e)} | " + " | ".join(f"{1e3 * e[:, j].mean():+.3f} / {1e3 * e[:, j].std():.3f}" for j in range(3))
              + " |", flush=True)
    e = np.concatenate(pooled)
    print(f"| pooled | {len(e)} | " + " | ".join(f"{1e3 * e[:, j].mean():+.3f} / {1e3 * e[:, j].std():.3f}" for j in range(3)) + " |")
    tag = "" if a.road_seed is None else f"_seed{a.road_seed}"
    (a.work / f"link_rotation_{a.length:g}m{tag}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
