"""Rotation error of the stitcher's keyframe-to-keyframe links against the simulator's truth (issue 12).

A chain's lateral error is the integral of its heading error, and its heading is the sum of the
keyframe links' rotations, so the per-link rotation error is the statistic that decides how a
strip drifts sideways; a 12-row table of largest position errors on one road is few independent
samples of it (rows on one road share its texture). For every new keyframe of a conditions
bundle, the link as the chain first registers it (keypoints at ``register_scale``) and the same
pair registered again on the finer keypoints (``fine_keyframe_link``) are both compared with the
true heading change between the two frames:

    .venv/bin/python -m bench.bench_link_rotation --work work-tmp/i12s8 [--road-seed 23] [--rows fps10 lane_change]

prints, per row and pooled, the bias and standard deviation in mrad of both. The bundles are the
ones ``bench.bench_stitch --conditions`` renders (the same ``--work`` folder reuses them).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def link_errors(bundle: Path, out: Path) -> np.ndarray:
    """(N, 2) rotation errors (rad) of the N keyframe links: keypoint link, fine link."""
    import cv2
    cv2.setNumThreads(1)
    from drivers.sim.truth import load_truth
    from rover.bundle import BundleReader
    from rover.config import RoverConfig
    from vision.cli import odometry_at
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
    with Stitcher(cfg, rd.camera(), out) as st:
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
                errs.append((math.atan2(seed[1, 0], seed[0, 0]) - true, math.atan2(r.rigid[1, 0], r.rigid[0, 0]) - true))
    return np.array(errs).reshape(-1, 2)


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
    print("| row | links | keypoint link bias / sd (mrad) | fine link bias / sd (mrad) |\n|---|---|---|---|", flush=True)
    for name in a.rows:
        b = condition_bundle(a.work, a.length, rows[name], road_seed=a.road_seed)
        e = link_errors(b, b.parent / "bench_link_rotation")
        pooled.append(e)
        out[name] = {"links": len(e), "keypoint_bias_mrad": 1e3 * e[:, 0].mean(), "keypoint_sd_mrad": 1e3 * e[:, 0].std(),
                     "fine_bias_mrad": 1e3 * e[:, 1].mean(), "fine_sd_mrad": 1e3 * e[:, 1].std()}
        r = out[name]
        print(f"| {name} | {r['links']} | {r['keypoint_bias_mrad']:+.3f} / {r['keypoint_sd_mrad']:.3f} | "
              f"{r['fine_bias_mrad']:+.3f} / {r['fine_sd_mrad']:.3f} |", flush=True)
    e = np.concatenate(pooled)
    print(f"| pooled | {len(e)} | {1e3 * e[:, 0].mean():+.3f} / {1e3 * e[:, 0].std():.3f} | "
          f"{1e3 * e[:, 1].mean():+.3f} / {1e3 * e[:, 1].std():.3f} |")
    tag = "" if a.road_seed is None else f"_seed{a.road_seed}"
    (a.work / f"link_rotation_{a.length:g}m{tag}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
