"""Keep the chain globally consistent: windowed bundle adjustment (step 6).

Poses are rigid motions (theta, tx, ty) of each frame's bird's-eye pixels into the strip.
Over the last ``k`` frames (the oldest held fixed) Gauss-Newton minimises the reprojection
error of the stored inlier correspondences between frame pairs plus a smoothness term on
consecutive motions (change of velocity per frame interval, rotation weighted by a lever
arm), which damps single bad registrations without ever dominating good ones.

:func:`adjust_window_mounts` also solves each frame's mount pitch and height (vision.mount):
a link's points move by the flows of both frames, and a zero-mean prior on every frame keeps
them from walking along the chain (only differences between frames are well seen). That prior is
weak (it must let each frame's vibration through), so the frames' common offset was hardly held:
on simulated roads the solve settled 0.9 mrad and 0.9 mm off, which shortened the chain by 0.2 %
(bench/RESULTS.md, Stitching, session 11). A stiff prior on the window's mean holds it.

``rot_priors`` (both functions): rows (i, j, dtheta, weight) that pull the rotation of frame i
relative to frame j towards ``dtheta`` (a gyro's rotation between the two frames), residual
``weight * (theta_i - theta_j - dtheta)`` in the links' px units (weight = point sigma px / prior
sigma rad).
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
    fsrc: np.ndarray | None = None   # (N,2,2) mount flows at src: [..., 0] px/rad pitch, [..., 1] px/m height
    fdst: np.ndarray | None = None   # and at dst
    weight: float = 1.0       # residual weight (inverse point noise relative to the other links)


def pose_to_matrix(p: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[0]), np.sin(p[0])
    return np.array([[c, -s, p[1]], [s, c, p[2]], [0.0, 0.0, 1.0]])


def matrix_to_pose(M: np.ndarray) -> np.ndarray:
    return np.array([np.arctan2(M[1, 0], M[0, 0]), M[0, 2], M[1, 2]])


def adjust_window(poses: list[np.ndarray], times_s: np.ndarray, links: list[Link], smoothness: float,
                  lever_px: float = 300.0, iterations: int = 3,
                  pivot_px: tuple[float, float] = (0.0, 0.0), rot_priors=None) -> list[np.ndarray]:
    """Refined 3x3 poses; ``poses[0]`` stays fixed. ``pivot_px``: the BEV point whose motion the
    smoothness term keeps steady (the footprint centre; (0, 0) = the pose's own translation)."""
    return _solve(poses, times_s, links, smoothness, lever_px, iterations, None, (0.0, 0.0), pivot_px, rot_priors)[0]


def adjust_window_mounts(poses: list[np.ndarray], mounts: np.ndarray, times_s: np.ndarray, links: list[Link],
                         smoothness: float, mount_weights: tuple[float, float], lever_px: float = 300.0,
                         iterations: int = 3, pivot_px: tuple[float, float] = (0.0, 0.0), rot_priors=None,
                         mean_weights: tuple[float, float] | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Refined poses and (n, 2) mounts (pitch rad, height m); links carry their flows.

    ``mount_weights``: prior rows' weights (keypoint px noise / mount sigma) of pitch and height,
    one pair for every frame or an (n, 2) array (a frame whose mount is not solved: a weight that
    holds it at the calibration). ``mean_weights``: weights (keypoint px noise / sigma) of a prior
    row each that holds the window's mean pitch and mean height at the calibration (None: none).
    """
    return _solve(poses, times_s, links, smoothness, lever_px, iterations, np.array(mounts, dtype=np.float64),
                  mount_weights, pivot_px, rot_priors, mean_weights)


def _solve(poses, times_s, links, smoothness, lever_px, iterations, mounts, mount_weights, pivot_px=(0.0, 0.0),
           rot_priors=None, mean_weights=None):
    n = len(poses)
    if n < 2 or not links:
        return poses, mounts
    d = 3 if mounts is None else 5              # per frame: angle, tx, ty (, pitch, height)
    x = np.array([matrix_to_pose(P) for P in poses])
    if mounts is not None:
        x = np.concatenate([x, mounts], axis=1)
    for _ in range(iterations):
        # the normal equations, accumulated block by block: a link touches two frames, a
        # smoothness row three, so a dense Jacobian (rows x all frames) is mostly zeros
        A = np.zeros((d * n, d * n))
        g = np.zeros(d * n)

        def add(cols: np.ndarray, J: np.ndarray, r: np.ndarray) -> None:
            A[np.ix_(cols, cols)] += J.T @ J
            g[cols] += J.T @ r

        for lk in links:
            pi, pj = x[lk.i], x[lk.j]
            a, b = lk.src, lk.dst
            if d == 5:
                a = a + pi[3] * lk.fsrc[..., 0] + pi[4] * lk.fsrc[..., 1]
                b = b + pj[3] * lk.fdst[..., 0] + pj[4] * lk.fdst[..., 1]
            ci, si = np.cos(pi[0]), np.sin(pi[0])
            cj, sj = np.cos(pj[0]), np.sin(pj[0])
            wa = np.stack([ci * a[:, 0] - si * a[:, 1] + pi[1], si * a[:, 0] + ci * a[:, 1] + pi[2]], 1)
            wb = np.stack([cj * b[:, 0] - sj * b[:, 1] + pj[1], sj * b[:, 0] + cj * b[:, 1] + pj[2]], 1)
            r = (wa - wb).ravel() * lk.weight
            # columns: frame i's d parameters, then frame j's
            J = np.zeros((len(r), 2 * d))
            J[:, 0] = np.stack([-si * a[:, 0] - ci * a[:, 1], ci * a[:, 0] - si * a[:, 1]], 1).ravel()
            J[0::2, 1] = 1.0
            J[1::2, 2] = 1.0
            J[:, d] = -np.stack([-sj * b[:, 0] - cj * b[:, 1], cj * b[:, 0] - sj * b[:, 1]], 1).ravel()
            J[0::2, d + 1] = -1.0
            J[1::2, d + 2] = -1.0
            if d == 5:
                for k in (0, 1):
                    fa, fb = lk.fsrc[..., k], lk.fdst[..., k]
                    J[:, 3 + k] = np.stack([ci * fa[:, 0] - si * fa[:, 1], si * fa[:, 0] + ci * fa[:, 1]], 1).ravel()
                    J[:, d + 3 + k] = -np.stack([cj * fb[:, 0] - sj * fb[:, 1], sj * fb[:, 0] + cj * fb[:, 1]], 1).ravel()
            cols = np.r_[d * lk.i:d * lk.i + d, d * lk.j:d * lk.j + d]
            if lk.i == lk.j:        # a frame linked to itself: both blocks on the same columns
                J = J[:, :d] + J[:, d:]
                cols = cols[:d]
            add(cols, J * lk.weight, r)
        # smoothness: velocity change between consecutive intervals (linear in the poses)
        w = np.sqrt(smoothness)
        q = pivot_px
        for k in range(2, n):
            dt1, dt0 = max(times_s[k] - times_s[k - 1], 1e-3), max(times_s[k - 1] - times_s[k - 2], 1e-3)
            dt_ref = 0.5 * (dt1 + dt0)
            coef = {k: dt_ref / dt1, k - 1: -dt_ref / dt1 - dt_ref / dt0, k - 2: dt_ref / dt0}
            # of the rotation (times the lever) and of the position of the pivot point: the
            # pose's own translation is BEV (0, 0)'s, a corner 0.4 m beside the footprint, and
            # smoothing that point's velocity turned every along-track step into a rotation
            r = np.zeros(3)
            J = np.zeros((3, 9))
            for slot, (m, c) in enumerate(sorted(coef.items())):
                cs, sn = np.cos(x[m, 0]), np.sin(x[m, 0])
                r += c * w * np.array([lever_px * x[m, 0], cs * q[0] - sn * q[1] + x[m, 1], sn * q[0] + cs * q[1] + x[m, 2]])
                J[:, 3 * slot:3 * slot + 3] = c * w * np.array([[lever_px, 0.0, 0.0], [-sn * q[0] - cs * q[1], 1.0, 0.0],
                                                                [cs * q[0] - sn * q[1], 0.0, 1.0]])
            cols = np.concatenate([np.arange(d * m, d * m + 3) for m in (k - 2, k - 1, k)])
            add(cols, J, r)
        if rot_priors:                            # rotation between two frames (a gyro)
            for i, j, dth, wt in rot_priors:
                add(np.array([d * i, d * j]), np.array([[wt, -wt]]), np.array([wt * (x[i, 0] - x[j, 0] - dth)]))
        if d == 5:                                # zero-mean mount prior on every frame
            mw = np.broadcast_to(np.asarray(mount_weights, dtype=np.float64), (n, 2))
            for m in range(n):
                for k in (0, 1):
                    col = d * m + 3 + k
                    A[col, col] += mw[m, k] ** 2
                    g[col] += mw[m, k] ** 2 * x[m, 3 + k]
            if mean_weights is not None:          # the window's mean mount at the calibration
                for k in (0, 1):
                    cols = np.arange(3 + k, d * n, d)
                    row = np.full((1, n), mean_weights[k] / n)
                    add(cols, row, row @ x[:, 3 + k])
        free = np.ones(d * n, bool)
        free[:3] = False                          # pose 0 fixed (its mount stays free)
        Af = A[np.ix_(free, free)] + 1e-9 * np.eye(int(free.sum()))
        delta = np.zeros(d * n)
        delta[free] = np.linalg.solve(Af, -g[free])
        x += delta.reshape(n, d)
        if np.abs(delta).max() < 1e-6:
            break
    return [pose_to_matrix(p[:3]) for p in x], (x[:, 3:] if d == 5 else None)
