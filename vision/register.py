"""Register: each new bird's-eye frame to the previous one (step 4).

SIFT keypoints and descriptors on a reduced copy of the BEV, ratio-test matching restricted
to candidates near the odometry-predicted position (the guided search), homography by DLT
inside RANSAC. The chain itself uses the rigid motion fitted to the RANSAC inliers: the BEV is
already metric, and perspective terms would explode when chained over tens of metres.
A result with too few inliers, a degenerate homography or a motion that disagrees with
odometry is rejected (``ok = False``, with the reason); the caller then uses the prediction
and flags the seam.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from core.errors import VisionError
from vision.lighting import LightingParams, feature_mask, normalise
from vision.weak_texture import DenseParams, reduce


@dataclass(frozen=True)
class RegisterParams:
    scale: float = 0.4                # SIFT runs on the BEV resized by this factor
    n_features: int = 500
    contrast_threshold: float = 0.02
    ratio: float = 0.8                # Lowe's ratio test
    search_radius_px: float = 40.0    # full-resolution BEV px around the predicted position
    ransac_px: float = 2.0            # full-resolution reprojection threshold
    min_inliers: int = 20
    min_inlier_share: float = 0.3
    max_disagreement_px: float = 25.0 # rigid motion vs odometry at the footprint centre
    max_rotation_deg: float = 3.0
    normalise: bool = False           # first rungs on the normalised view (the ladder's rung 3 uses it anyway)
    lift_below_dn: float = 4.8        # local contrast (DN) below which keypoints see a stretched frame; 0 = never (a normal road: 5-7.5)
    lift_to_dn: float = 6.5           # the local contrast it is stretched to (a normal road at a normal exposure)
    max_lift: float = 3.0
    dense_scale: float = DenseParams.scale   # the weak-texture matcher's view (0 = none)


@dataclass
class Features:
    xy: np.ndarray                    # (N, 2) full-resolution BEV px
    desc: np.ndarray                  # (N, 128) float32
    small: np.ndarray | None = None   # the BEV reduced to ``scale``: the lighting-robust views come from it
    dense: np.ndarray | None = None   # normalised reduced view for vision.weak_texture, once asked for
    alt: "Features | None" = None     # keypoints of the normalised view, once asked for


@dataclass
class Registration:
    ok: bool
    reason: str                       # "" when ok
    H: np.ndarray | None              # homography new BEV px -> previous BEV px (RANSAC/DLT)
    rigid: np.ndarray | None          # 3x3 rigid motion new -> previous fitted to the inliers
    inliers: int
    matches: int
    src: np.ndarray | None = None     # inlier points in the new frame
    dst: np.ndarray | None = None     # and in the previous frame


class Registrar:
    """Holds the SIFT detector and matcher (not thread-safe: one per pipeline)."""

    def __init__(self, params: RegisterParams = RegisterParams()):
        self.params = params
        self._sift = cv2.SIFT_create(nfeatures=params.n_features, contrastThreshold=params.contrast_threshold)
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        sc = params.scale
        # window and border scale are physical sizes (~38 mm, ~10 mm): on the reduced image
        self._lp = LightingParams(window_px=max(5, int(round(38 * sc)) | 1), edge_sigma_px=max(1.0, 10.0 * sc))

    def detect(self, bev_gray: np.ndarray) -> Features:
        """Keypoints of the BEV as it is (the accurate first rungs), masked where pixels are clipped.

        The lighting-normalised view (for the dense matcher and the keypoints of the ladder's
        lighting-robust rung) is made from the kept reduced image only when a rung asks for it.
        """
        if bev_gray.ndim != 2:
            raise VisionError("registration needs a single-channel BEV")
        p = self.params
        sc = p.scale
        small = cv2.resize(bev_gray, None, fx=sc, fy=sc, interpolation=cv2.INTER_AREA) if sc != 1 else bev_gray
        if p.normalise:
            f = self._keypoints(*self._lit(small))
        else:
            clipped = (small >= self._lp.saturated_dn) | (small <= self._lp.crushed_dn)
            f = self._keypoints(_lift_contrast(small, p), _clip_mask(clipped, self._lp) if clipped.any() else None)
        f.small = small
        return f

    def _lit(self, small: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return normalise(small, self._lp), feature_mask(small, self._lp)

    def normalised(self, f: Features) -> Features:
        """Keypoints on the lighting-normalised, shadow-border-masked view (computed once, cached)."""
        if f.alt is None:
            if f.small is None:
                return f
            f.alt = self._keypoints(*self._lit(f.small))
        return f.alt

    def dense_view(self, f: Features) -> np.ndarray | None:
        """The normalised view reduced for vision.weak_texture (computed once, cached)."""
        if f.dense is None and f.small is not None and self.params.dense_scale > 0:
            # resize with fx keeps fx as the exact scale (dsize is only rounded)
            f.dense = reduce(normalise(f.small, self._lp), self.params.dense_scale / self.params.scale)
        return f.dense

    def _keypoints(self, small: np.ndarray, mask: np.ndarray | None) -> Features:
        sc = self.params.scale
        kps, desc = self._sift.detectAndCompute(small, mask)
        if not kps or desc is None:
            return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
        # INTER_AREA maps pixel centres: full = (small + 0.5) / sc - 0.5
        xy = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / sc - 0.5
        return Features(xy, desc)

    def register(self, new: Features, prev: Features, predicted: np.ndarray,
                 centre_px: tuple[float, float], widen: float = 1.0) -> Registration:
        """Motion new -> prev, searched around ``predicted`` (3x3, new BEV px -> prev BEV px).

        ``widen`` multiplies the search radius and the allowed disagreement with odometry
        (the ladder's wider odometry-guided rung).
        """
        p = self.params
        if widen != 1.0:
            p = replace(p, search_radius_px=p.search_radius_px * widen,
                        max_disagreement_px=p.max_disagreement_px * widen)
        if len(new.xy) < p.min_inliers or len(prev.xy) < p.min_inliers:
            return Registration(False, f"too few keypoints ({len(new.xy)}/{len(prev.xy)})", None, None, 0, 0)
        guess = _apply(predicted, new.xy)
        # only keypoints that can have a partner within the search radius take part: the same
        # matches as over all of them (the mask excludes the rest), on the overlap's share of the work
        r = p.search_radius_px
        qi = np.nonzero(np.all((guess >= prev.xy.min(axis=0) - r) & (guess <= prev.xy.max(axis=0) + r), axis=1))[0]
        if len(qi) < p.min_inliers:
            return Registration(False, f"too few matches ({len(qi)} keypoints in the overlap)", None, None, 0, 0)
        ti = np.nonzero(np.all((prev.xy >= guess[qi].min(axis=0) - r) & (prev.xy <= guess[qi].max(axis=0) + r), axis=1))[0]
        g, t = guess[qi], prev.xy[ti]
        # |a - b|^2 expanded: no (N, M, 2) temporary
        d2 = (g ** 2).sum(1)[:, None] + (t ** 2).sum(1)[None, :] - 2.0 * g @ t.T
        mask = (d2 <= r ** 2).astype(np.uint8)
        pairs = self._matcher.knnMatch(new.desc[qi], prev.desc[ti], k=2, mask=mask)
        good = []
        for m in pairs:
            if len(m) == 1 or (len(m) == 2 and m[0].distance < p.ratio * m[1].distance):
                good.append((qi[m[0].queryIdx], ti[m[0].trainIdx]))
        if len(good) < p.min_inliers:
            return Registration(False, f"too few matches ({len(good)})", None, None, 0, len(good))
        idx = np.array(good)
        src, dst = new.xy[idx[:, 0]], prev.xy[idx[:, 1]]
        H, inl = cv2.findHomography(src, dst, cv2.RANSAC, p.ransac_px, maxIters=2000, confidence=0.995)
        if H is None or inl is None:
            return Registration(False, "RANSAC found no homography", None, None, 0, len(good))
        inl = inl.ravel().astype(bool)
        n_in = int(inl.sum())
        src, dst = src[inl], dst[inl]
        if n_in < p.min_inliers or n_in < p.min_inlier_share * len(good):
            return Registration(False, f"too few inliers ({n_in} of {len(good)})", H, None, n_in, len(good))
        det = float(np.linalg.det(H[:2, :2] / H[2, 2]))
        if not (0.9 < det < 1.1) or np.abs(H[2, :2]).max() > 2e-4:
            return Registration(False, f"degenerate homography (det {det:.3f})", H, None, n_in, len(good))
        # rigid motion of the homography over the inliers' box, sampled evenly: fitting the
        # keypoints themselves lets their uneven spread turn pitch keystone into rotation noise
        lo, hi = src.min(axis=0), src.max(axis=0)
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 8), np.linspace(lo[1], hi[1], 8))
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        rigid = fit_rigid(grid, _apply(H, grid))
        c = np.array([centre_px], dtype=np.float64)
        gap = float(np.linalg.norm(_apply(rigid, c) - _apply(predicted, c)))
        rot = float(np.degrees(np.arctan2(rigid[1, 0], rigid[0, 0])))
        if gap > p.max_disagreement_px:
            return Registration(False, f"disagrees with odometry by {gap:.1f} px", H, rigid, n_in, len(good), src, dst)
        if abs(rot) > p.max_rotation_deg:
            return Registration(False, f"rotation {rot:.2f} deg implausible", H, rigid, n_in, len(good), src, dst)
        return Registration(True, "", H, rigid, n_in, len(good), src, dst)


def refine_pairs(new_gray: np.ndarray, old_gray: np.ndarray, src: np.ndarray, dst: np.ndarray,
                 window_px: int = 25, max_shift_px: float = 2.0, max_roundtrip_px: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Matched pairs ``src`` (new frame) -> ``dst`` (old frame) located again to a fraction of a pixel.

    Keypoints found on a reduced view sit ~0.4 full-resolution px from where their patch lies, and
    a link's rotation is that noise over the pairs' lever arm. Each pair is aligned again by its
    patch's gradients (Lucas-Kanade, ``window_px`` square, full resolution, no pyramid: the match
    is the start) from the new frame to the old and back; a pair is kept when the round trip
    closes within ``max_roundtrip_px`` and it moved at most ``max_shift_px`` from its match.
    Returns the kept pairs (new, old), full-resolution px.
    """
    if len(src) == 0:
        return src, dst
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.005)
    win = (int(window_px), int(window_px))
    p0 = np.ascontiguousarray(src, dtype=np.float32).reshape(-1, 1, 2)
    p1, ok1, _ = cv2.calcOpticalFlowPyrLK(new_gray, old_gray, p0, np.ascontiguousarray(dst, dtype=np.float32).reshape(-1, 1, 2),
                                          winSize=win, maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, criteria=crit)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(old_gray, new_gray, p1, p0.copy(), winSize=win, maxLevel=0,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, criteria=crit)
    moved = p1.reshape(-1, 2).astype(np.float64)
    keep = (ok1.ravel() == 1) & (ok2.ravel() == 1) \
        & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < max_roundtrip_px) \
        & (np.linalg.norm(moved - dst, axis=1) < max_shift_px)
    return src[keep], moved[keep]


CORNER_QUALITY = 0.005     # of the strongest corner's response: the road's faint texture counts
CORNER_SPACING_PX = 6      # corners this far apart at least: ~1300 over a keyframe overlap
CORNER_BLOCK_PX = 7


def track(new_gray: np.ndarray, old_gray: np.ndarray, motion: np.ndarray, window_px: int = 25,
          max_corners: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Pairs new frame -> old frame found by tracking the new frame's corners into the old one.

    ``motion`` (3x3, new px -> old px, e.g. a keypoint link) places each corner; :func:`refine_pairs`
    then aligns its patch. Corners (Shi-Tomasi, 6 px apart) cover the overlap evenly where keypoint
    inliers cluster, and an uneven spread with the two frames' different keystone turns into a
    rotation bias of the link. Returns the tracked pairs (new, old), full-resolution px.
    """
    corners = cv2.goodFeaturesToTrack(new_gray, max_corners, CORNER_QUALITY, CORNER_SPACING_PX, blockSize=CORNER_BLOCK_PX)
    if corners is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    src = corners.reshape(-1, 2).astype(np.float64)
    guess = _apply(motion, src)
    h, w = old_gray.shape[:2]
    m = window_px / 2 + 2
    inside = (guess[:, 0] >= m) & (guess[:, 0] <= w - 1 - m) & (guess[:, 1] >= m) & (guess[:, 1] <= h - 1 - m)
    return refine_pairs(new_gray, old_gray, src[inside], guess[inside], window_px)


def _lift_contrast(small: np.ndarray, p: RegisterParams) -> np.ndarray:
    """A dull frame (under-exposed, wet, smooth) stretched linearly to the usual local contrast.

    SIFT's contrast threshold is absolute: an exposure step down halves the keypoints and
    the rotation of the links gets noisier. A linear stretch keeps every shape (SIFT is
    invariant to it otherwise); frames at normal contrast are left exactly as they are.
    """
    if p.lift_below_dn <= 0:
        return small
    g = small.astype(np.float32)
    local = float((g - cv2.GaussianBlur(g, (0, 0), 4.0))[::2, ::2].std())
    if local >= p.lift_below_dn:
        return small
    k = min(p.max_lift, p.lift_to_dn / max(local, 0.5))
    m = float(g.mean())
    return np.clip((g - m) * k + m, 0, 255).astype(np.uint8)


def _clip_mask(clipped: np.ndarray, lp: LightingParams) -> np.ndarray:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * lp.mask_grow_px + 1,) * 2)
    return np.where(cv2.dilate(clipped.astype(np.uint8), k) > 0, 0, 255).astype(np.uint8)


def _apply(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ M.T
    return p[:, :2] / p[:, 2:3]


apply_h = _apply


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rotation + translation (no scale) taking ``src`` onto ``dst`` (Kabsch)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    S = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(S)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = cd - R @ cs
    M = np.eye(3)
    M[:2, :2], M[:2, 2] = R, t
    return M

