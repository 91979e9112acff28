"""The windowed bundle adjustment's cost: normal equations by blocks against the dense Jacobian.

vision.bundle_adjust accumulates J^T J link by link (a link touches two frames, a smoothness row
three). Until session 14 it stacked one dense Jacobian over every frame's columns, mostly zeros,
and a tracked link brings 1500 pairs (3000 rows). This bench keeps that dense formulation as the
baseline (:func:`dense_step`, the same residuals), solves the same windows both ways in one run,
and prints the CPU time of each, their ratio and the largest difference of the results:

    .venv/bin/python -m bench.bench_adjust [--windows 40] [--tracked-share 0.3]

Windows are shaped like the stitcher's: ``ba_window`` 10 frames at 10 fps, each frame linked to
the previous one and every third to the frame three back, 60 keypoint pairs a link or 1500 tracked
pairs (``--tracked-share`` of the links), mount flows at every pair, half the frames' mounts free,
the window's mean mount held, a gyro prior between consecutive frames.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vision.bundle_adjust import Link, adjust_window_mounts, matrix_to_pose, pose_to_matrix


def dense_step(poses, mounts, times_s, links, smoothness, mount_weights, lever_px=300.0, iterations=3,
               pivot_px=(0.0, 0.0), rot_priors=None, mean_weights=None):
    """The session-13 solver (one dense Jacobian over all frames), for the comparison only."""
    n, d = len(poses), 5
    x = np.concatenate([np.array([matrix_to_pose(P) for P in poses]), np.array(mounts, np.float64)], axis=1)
    for _ in range(iterations):
        rows_J, rows_r = [], []
        for lk in links:
            pi, pj = x[lk.i], x[lk.j]
            a = lk.src + pi[3] * lk.fsrc[..., 0] + pi[4] * lk.fsrc[..., 1]
            b = lk.dst + pj[3] * lk.fdst[..., 0] + pj[4] * lk.fdst[..., 1]
            ci, si, cj, sj = np.cos(pi[0]), np.sin(pi[0]), np.cos(pj[0]), np.sin(pj[0])
            wa = np.stack([ci * a[:, 0] - si * a[:, 1] + pi[1], si * a[:, 0] + ci * a[:, 1] + pi[2]], 1)
            wb = np.stack([cj * b[:, 0] - sj * b[:, 1] + pj[1], sj * b[:, 0] + cj * b[:, 1] + pj[2]], 1)
            r = (wa - wb).ravel() * lk.weight
            J = np.zeros((len(r), d * n))
            J[:, d * lk.i] = np.stack([-si * a[:, 0] - ci * a[:, 1], ci * a[:, 0] - si * a[:, 1]], 1).ravel()
            J[0::2, d * lk.i + 1] = 1.0
            J[1::2, d * lk.i + 2] = 1.0
            J[:, d * lk.j] -= np.stack([-sj * b[:, 0] - cj * b[:, 1], cj * b[:, 0] - sj * b[:, 1]], 1).ravel()
            J[0::2, d * lk.j + 1] -= 1.0
            J[1::2, d * lk.j + 2] -= 1.0
            for k in (0, 1):
                fa, fb = lk.fsrc[..., k], lk.fdst[..., k]
                J[:, d * lk.i + 3 + k] = np.stack([ci * fa[:, 0] - si * fa[:, 1], si * fa[:, 0] + ci * fa[:, 1]], 1).ravel()
                J[:, d * lk.j + 3 + k] -= np.stack([cj * fb[:, 0] - sj * fb[:, 1], sj * fb[:, 0] + cj * fb[:, 1]], 1).ravel()
            rows_J.append(J * lk.weight)
            rows_r.append(r)
        w, q = np.sqrt(smoothness), pivot_px
        for k in range(2, n):
            dt1, dt0 = max(times_s[k] - times_s[k - 1], 1e-3), max(times_s[k - 1] - times_s[k - 2], 1e-3)
            dt_ref = 0.5 * (dt1 + dt0)
            r, J = np.zeros(3), np.zeros((3, d * n))
            for m, c in {k: dt_ref / dt1, k - 1: -dt_ref / dt1 - dt_ref / dt0, k - 2: dt_ref / dt0}.items():
                cs, sn = np.cos(x[m, 0]), np.sin(x[m, 0])
                r += c * w * np.array([lever_px * x[m, 0], cs * q[0] - sn * q[1] + x[m, 1], sn * q[0] + cs * q[1] + x[m, 2]])
                J[:, d * m:d * m + 3] = c * w * np.array([[lever_px, 0.0, 0.0], [-sn * q[0] - cs * q[1], 1.0, 0.0],
                                                          [cs * q[0] - sn * q[1], 0.0, 1.0]])
            rows_J.append(J)
            rows_r.append(r)
        if rot_priors:
            J, r = np.zeros((len(rot_priors), d * n)), np.zeros(len(rot_priors))
            for m, (i, j, dth, wt) in enumerate(rot_priors):
                J[m, d * i], J[m, d * j] = wt, -wt
                r[m] = wt * (x[i, 0] - x[j, 0] - dth)
            rows_J.append(J)
            rows_r.append(r)
        mw = np.broadcast_to(np.asarray(mount_weights, np.float64), (n, 2))
        J = np.zeros((2 * n, d * n))
        for m in range(n):
            J[2 * m, d * m + 3], J[2 * m + 1, d * m + 4] = mw[m, 0], mw[m, 1]
        rows_J.append(J)
        rows_r.append((x[:, 3:] * mw).ravel())
        if mean_weights is not None:
            J = np.zeros((2, d * n))
            J[0, 3::d], J[1, 4::d] = mean_weights[0] / n, mean_weights[1] / n
            rows_J.append(J)
            rows_r.append(J @ x.ravel())
        J, r = np.concatenate(rows_J), np.concatenate(rows_r)
        free = np.ones(d * n, bool)
        free[:3] = False
        J = J[:, free]
        delta = np.zeros(d * n)
        delta[free] = np.linalg.solve(J.T @ J + 1e-9 * np.eye(J.shape[1]), -J.T @ r)
        x += delta.reshape(n, d)
        if np.abs(delta).max() < 1e-6:
            break
    return [pose_to_matrix(p[:3]) for p in x], x[:, 3:]


def window(rng: np.random.Generator, tracked_share: float, n: int = 10):
    """One window shaped like the stitcher's (module docstring)."""
    poses = [pose_to_matrix(np.array([rng.normal(0, 0.01), 120.0 * k + rng.normal(0, 2), rng.normal(0, 2)])) for k in range(n)]
    mounts = rng.normal(0, 1e-3, (n, 2))
    links = []
    for k in range(1, n):
        for j in [k - 1] + ([k - 3] if k >= 3 and k % 3 == 0 else []):
            m = 1500 if rng.random() < tracked_share else 60
            src = rng.uniform(0, 800, (m, 2))
            dst = src + [120.0 * (k - j), 0.0] + rng.normal(0, 0.5, (m, 2))
            links.append(Link(k, j, src, dst, rng.normal(0, 300, (m, 2, 2)), rng.normal(0, 300, (m, 2, 2)), 1.0))
    free = rng.random((n, 1)) < 0.5
    mw = np.where(free, [[1.0, 1.0]], [[100.0, 100.0]]) * [143.0, 250.0]
    priors = [(k, k - 1, float(rng.normal(0, 1e-3)), 50.0) for k in range(1, n)]
    return dict(poses=poses, mounts=mounts, times_s=np.arange(n) * 0.1, links=links, smoothness=0.05,
                mount_weights=mw, pivot_px=(400.0, 300.0), rot_priors=priors, mean_weights=(4000.0, 7000.0))


def run(windows: int, tracked_share: float, seed: int = 14) -> dict:
    rng = np.random.default_rng(seed)
    probs = [window(rng, tracked_share) for _ in range(windows)]
    t_dense = t_blocks = 0.0
    worst_px = worst_mount = 0.0
    for k in range(2):                      # interleaved twice: the machine's load moves both alike
        for p in probs:
            t0 = time.process_time()
            pd, md = dense_step(**p)
            t1 = time.process_time()
            pb, mb = adjust_window_mounts(**p)
            t2 = time.process_time()
            t_dense, t_blocks = t_dense + (t1 - t0), t_blocks + (t2 - t1)
            worst_px = max(worst_px, max(float(np.abs(a - b).max()) for a, b in zip(pd, pb)))
            worst_mount = max(worst_mount, float(np.abs(md - mb).max()))
    per = 2 * windows
    return {"windows": windows, "tracked_share": tracked_share, "dense_ms": round(1e3 * t_dense / per, 2),
            "blocks_ms": round(1e3 * t_blocks / per, 2), "speedup": round(t_dense / max(t_blocks, 1e-12), 2),
            "max_pose_difference": worst_px, "max_mount_difference": worst_mount}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=40)
    ap.add_argument("--tracked-share", type=float, nargs="+", default=[0.0, 0.3])
    args = ap.parse_args(argv)
    for share in args.tracked_share:
        print(json.dumps(run(args.windows, share)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
