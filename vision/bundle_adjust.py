"""Keep the chain globally consistent: windowed bundle adjustment (step 6).

Poses are rigid motions (theta, tx, ty) of each frame's bird's-eye pixels into the strip.
Over the last ``k`` frames (the oldest held fixed) Gauss-Newton minimises the reprojection
error of the stored inlier correspondences between frame pairs plus a smoothness term on
consecutive motions (change of velocity per frame interval, rotation weighted by a lever
arm), which damps single bad registrations without ever dominating good ones.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Link:
    i: int                    # newer frame (position in the window list)
    j: int                    # older frame
    src: np.ndarray           # (N,2) BEV px in frame i
    dst: np.ndarray           # (N,2) BEV px in frame j


def pose_to_matrix(p: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[0]), np.sin(p[0])
    return np.array([[c, -s, p[1]], [s, c, p[2]], [0.0, 0.0, 1.0]])


def matrix_to_pose(M: np.ndarray) -> np.ndarray:
    return np.array([np.arctan2(M[1, 0], M[0, 0]), M[0, 2], M[1, 2]])


def adjust_window(poses: list[np.ndarray], times_s: np.ndarray, links: list[Link], smoothness: float,
                  lever_px: float = 300.0, iterations: int = 3) -> list[np.ndarray]:
    """Refined 3x3 poses; ``poses[0]`` stays fixed."""
    n = len(poses)
    if n < 2 or not links:
        return poses
    x = np.array([matrix_to_pose(P) for P in poses])
    for _ in range(iterations):
        rows_J, rows_r = [], []
        for lk in links:
            pi, pj = x[lk.i], x[lk.j]
            ci, si = np.cos(pi[0]), np.sin(pi[0])
            cj, sj = np.cos(pj[0]), np.sin(pj[0])
            a, b = lk.src, lk.dst
            wa = np.stack([ci * a[:, 0] - si * a[:, 1] + pi[1], si * a[:, 0] + ci * a[:, 1] + pi[2]], 1)
            wb = np.stack([cj * b[:, 0] - sj * b[:, 1] + pj[1], sj * b[:, 0] + cj * b[:, 1] + pj[2]], 1)
            r = (wa - wb).ravel()
            J = np.zeros((len(r), 3 * n))
            da = np.stack([-si * a[:, 0] - ci * a[:, 1], ci * a[:, 0] - si * a[:, 1]], 1).ravel()
            db = np.stack([-sj * b[:, 0] - cj * b[:, 1], cj * b[:, 0] - sj * b[:, 1]], 1).ravel()
            J[:, 3 * lk.i] = da
            J[0::2, 3 * lk.i + 1] = 1.0
            J[1::2, 3 * lk.i + 2] = 1.0
            J[:, 3 * lk.j] -= db
            J[0::2, 3 * lk.j + 1] -= 1.0
            J[1::2, 3 * lk.j + 2] -= 1.0
            rows_J.append(J)
            rows_r.append(r)
        # smoothness: velocity change between consecutive intervals (linear in the poses)
        w = np.sqrt(smoothness)
        scale = np.array([lever_px, 1.0, 1.0])
        for k in range(2, n):
            dt1, dt0 = max(times_s[k] - times_s[k - 1], 1e-3), max(times_s[k - 1] - times_s[k - 2], 1e-3)
            dt_ref = 0.5 * (dt1 + dt0)
            coef = {k: dt_ref / dt1, k - 1: -dt_ref / dt1 - dt_ref / dt0, k - 2: dt_ref / dt0}
            r = sum(c * x[m] for m, c in coef.items()) * scale * w
            J = np.zeros((3, 3 * n))
            for m, c in coef.items():
                J[:, 3 * m:3 * m + 3] = np.diag(scale * w * c)
            rows_J.append(J)
            rows_r.append(r)
        J = np.concatenate(rows_J)[:, 3:]        # pose 0 fixed
        r = np.concatenate(rows_r)
        A = J.T @ J + 1e-9 * np.eye(J.shape[1])
        delta = np.linalg.solve(A, -J.T @ r)
        x[1:] += delta.reshape(-1, 3)
        if np.abs(delta).max() < 1e-6:
            break
    return [pose_to_matrix(p) for p in x]
