"""A second matcher for weak texture: phase correlation, then ECC, on the rectified views.

Used by the registration ladder (``vision.stitch``) when keypoint matching fails: fresh
smooth surfaces, wet patches or exposure steps leave too few repeatable keypoints, but a
dense method still sees the faint texture of the whole overlap. Both images are the
lighting-normalised BEVs (``vision.lighting.normalise``) reduced by ``scale``. The new view
is warped into the older one with the odometry prediction, phase correlation (OpenCV's
``phaseCorrelate``, Hanning window) finds the remaining shift, and ECC
(``findTransformECC``, Euclidean motion, on the overlap only) refines shift and rotation.
The result is accepted only if the ECC correlation is high enough and the motion stays
within ``max_disagreement_px`` of the prediction. With ``keystone``, a homography ECC seeded
by the rigid result gives the link's pairs, so that they keep the two frames' pitch and height
difference for the mount solve (``src_keystone``; the rigid motion and its pairs stay the ones checked).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


KEYSTONE_POINTS = 150                 # pairs of a keystone link (40: the fitted pitch 30 % high on a test pair)
KEYSTONE_MAX_PX = 8.0                 # a homography further than this from the rigid motion (full-res px) is not used


@dataclass(frozen=True)
class DenseParams:
    scale: float = 0.4                # images are this share of the full BEV (0.25: 1.5-2x the rotation noise)
    min_overlap: float = 0.25         # of the older view's area
    min_correlation: float = 0.45     # ECC's normalised correlation at convergence
    max_disagreement_px: float = 60.0 # full-resolution px at the footprint centre
    max_rotation_deg: float = 3.0
    ecc_iterations: int = 40
    link_points: int = 40             # grid points handed to the bundle adjustment
    min_isotropy: float = 0.15        # weaker / stronger gradient direction of the overlap (aperture)
    keystone: bool = False            # the link's pairs from a homography ECC seeded by the rigid one (below)


@dataclass
class DenseResult:
    ok: bool
    reason: str
    rigid: np.ndarray | None          # 3x3 new full-res BEV px -> older full-res BEV px
    correlation: float = 0.0
    src: np.ndarray | None = None     # grid points in the new frame (full res) ...
    dst: np.ndarray | None = None     # ... and where the motion puts them in the older one
    src_keystone: np.ndarray | None = None   # with ``keystone``: the same points of dst through the homography


def reduce(normalised: np.ndarray, fx: float) -> np.ndarray:
    """float32 zero-mean copy of ``normalised`` resized by ``fx`` (the exact scale: resize keeps it)."""
    small = cv2.resize(normalised, None, fx=fx, fy=fx, interpolation=cv2.INTER_AREA).astype(np.float32)
    return small - 128.0


def _small_from_full(s: float) -> np.ndarray:
    # resize's pixel-centre convention: small = (full + 0.5) * s - 0.5
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1.0]])


def register_dense(new_small: np.ndarray, old_small: np.ndarray, predicted: np.ndarray,
                   centre_px: tuple[float, float], p: DenseParams = DenseParams()) -> DenseResult:
    """Rigid motion new -> old near ``predicted`` (3x3, full-res BEV px; views at ``p.scale``)."""
    h, w = old_small.shape
    S = _small_from_full(p.scale)
    A = S @ predicted @ np.linalg.inv(S)
    warped = cv2.warpAffine(new_small, A[:2], (w, h), flags=cv2.INTER_LINEAR)
    valid = cv2.warpAffine(np.ones_like(new_small, np.uint8), A[:2], (w, h), flags=cv2.INTER_NEAREST)
    valid = cv2.erode(valid, np.ones((5, 5), np.uint8))
    share = float(valid.mean())
    if share < p.min_overlap:
        return DenseResult(False, f"overlap {100 * share:.0f} % too small for the dense matcher", None)
    # aperture problem: texture that only varies across travel (a long crack on a smooth
    # surface) pins one direction; the match would return the odometry guess in the other
    region = np.where(valid > 0, old_small, 0).astype(np.float32)
    gx = cv2.Sobel(region, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(region, cv2.CV_32F, 0, 1)
    m = valid > 0
    J = np.array([[float((gx[m] ** 2).sum()), float((gx[m] * gy[m]).sum())],
                  [float((gx[m] * gy[m]).sum()), float((gy[m] ** 2).sum())]])
    ev = np.linalg.eigvalsh(J)
    iso = float(ev[0] / max(ev[1], 1e-9))
    if iso < p.min_isotropy:
        return DenseResult(False, f"texture constrains one direction only (isotropy {iso:.2f})", None)
    ys, xs = np.nonzero(valid)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    win = cv2.createHanningWindow((int(x1 - x0), int(y1 - y0)), cv2.CV_32F)
    a = np.where(valid[y0:y1, x0:x1] > 0, old_small[y0:y1, x0:x1], 0).astype(np.float32)
    b = np.where(valid[y0:y1, x0:x1] > 0, warped[y0:y1, x0:x1], 0).astype(np.float32)
    (sx, sy), response = cv2.phaseCorrelate(b, a, win)
    # the warped new view sits at (sx, sy) from the old one: shift it there
    A = np.array([[1, 0, sx], [0, 1, sy], [0, 0, 1.0]]) @ A
    # ECC: warp maps template (old) coords into input (new) coords, i.e. the inverse of A
    W = np.linalg.inv(A)[:2].astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, p.ecc_iterations, 1e-4)
    try:
        cc, W = cv2.findTransformECC(old_small, new_small, W, cv2.MOTION_EUCLIDEAN, crit, valid, 3)
    except cv2.error as e:
        return DenseResult(False, f"dense matcher did not converge ({str(e).splitlines()[-1][:60]})", None)
    Ws = np.vstack([W.astype(np.float64), [0, 0, 1.0]])
    A = np.linalg.inv(Ws)
    rigid = np.linalg.inv(S) @ A @ S
    rigid[2] = (0, 0, 1.0)
    c = np.array([centre_px[0], centre_px[1], 1.0])
    gap = float(np.linalg.norm((rigid @ c)[:2] - (predicted @ c)[:2] / (predicted @ c)[2]))
    rot = float(np.degrees(np.arctan2(rigid[1, 0], rigid[0, 0])))
    if cc < p.min_correlation:
        return DenseResult(False, f"dense match correlation {cc:.2f} too low (phase peak {response:.2f})",
                           None, float(cc))
    if gap > p.max_disagreement_px or abs(rot) > p.max_rotation_deg:
        return DenseResult(False, f"dense match disagrees with odometry ({gap:.0f} px, {rot:.1f} deg)", None, float(cc))
    # correspondences over the overlap for the bundle adjustment
    yy, xx = np.nonzero(valid[::4, ::4])
    # the mount fit needs the keystone seen over the whole overlap: more points than the adjustment takes
    n = max(p.link_points, KEYSTONE_POINTS) if p.keystone else p.link_points
    pick = np.linspace(0, len(xx) - 1, min(len(xx), n)).astype(int)
    old_pts = np.stack([xx[pick] * 4, yy[pick] * 4, np.ones(len(pick))], 1).astype(np.float64)
    old_full = (old_pts @ np.linalg.inv(S).T)[:, :2]
    from vision.register import apply_h        # vision.register builds on this module
    src = apply_h(np.linalg.inv(rigid), old_full)
    src_keystone = None
    if p.keystone:
        # a rigid motion has no room for the two frames' pitch and height difference (a keystone
        # and a stretch of the BEV), so it shows up as a shift of a few mm along the track; the
        # homography keeps it in the pairs, where the mount fit (vision.mount) can take it out
        H = _homography(old_small, new_small, Ws, valid, crit, S, rigid)
        if H is not None:
            src_keystone = _rotation_of(apply_h(np.linalg.inv(H), old_full), src)
    return DenseResult(True, "", rigid, float(cc), src, old_full, src_keystone)


def _rotation_of(src_h: np.ndarray, src_r: np.ndarray) -> np.ndarray:
    """``src_h`` (the homography's points) turned about their centroid so that, as pairs with the
    same older points, they carry the rotation of ``src_r`` (the Euclidean match): the keystone of
    the homography, the rotation of the 3-parameter fit (on weak texture the homography's rotation
    was the noisier: the chain's heading drifted)."""
    ch, cr = src_h.mean(0), src_r.mean(0)
    a, b = src_h - ch, src_r - cr
    dtheta = math.atan2(float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()), float((a * b).sum()))
    c, s = math.cos(dtheta), math.sin(dtheta)
    return ch + a @ np.array([[c, s], [-s, c]])


def _homography(old_small, new_small, Ws, valid, crit, S, rigid) -> np.ndarray | None:
    """The full-res homography new -> old from ECC seeded by the Euclidean warp ``Ws``, or None when it
    does not converge or strays from the rigid motion by more than a few px over the overlap."""
    try:
        _, Wh = cv2.findTransformECC(old_small, new_small, Ws.astype(np.float32), cv2.MOTION_HOMOGRAPHY, crit, valid, 3)
    except cv2.error:
        return None
    Hs = np.linalg.inv(Wh.astype(np.float64))
    H = np.linalg.inv(S) @ Hs @ S
    H /= H[2, 2]
    from vision.register import apply_h
    h, w = old_small.shape
    corners = apply_h(np.linalg.inv(S), np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64))
    gap = np.abs(apply_h(np.linalg.inv(H), corners) - apply_h(np.linalg.inv(rigid), corners)).max()
    return H if gap <= KEYSTONE_MAX_PX else None
