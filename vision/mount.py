"""Per-frame camera pitch and height from the registration (issue 12).

The bird's-eye view is made with the calibrated tilt and height. A vibrating mount pitches the
camera by a few tenths of a degree and bobs it by millimetres from frame to frame, so each BEV
is stretched along travel and scaled about the camera nadir by a different amount: a pitch of
0.3 deg moves the footprint by ~4 mm, which a rigid chain reads as a jump of the camera
position. To first order (the errors are milliradians) a frame whose mount is off by pitch
``d`` (rad) and height ``e`` (m) shows at BEV pixel ``p`` the ground that the calibrated view
puts at ``p + d * Fp(p) + e * Fh(p)``; the flows come from the camera model.

:func:`fit_link` fits the rigid motion of a registration link together with the new frame's
pitch and height (the older frame's are already estimated), with a zero-mean prior on both: the
vibration is zero-mean about the calibration, which keeps the estimates from walking along the
chain. :meth:`MountModel.correction` is the exact homography for painting.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.camera_model import CameraModel
from vision.rectify import Rectifier
from vision.register import apply_h, fit_rigid

_EPS_RAD = 1e-3
_EPS_M = 1e-3
MOUNT_LIMIT_SIGMA = 5.0         # estimates are clipped to this many prior sigmas


@dataclass(frozen=True)
class MountPrior:
    pitch_sigma_rad: float = math.radians(0.2)   # RMS pitch vibration expected about the calibration
    height_sigma_m: float = 0.002
    point_sigma_px: float = 0.5                  # registration noise of one keypoint coordinate, full-res BEV px


@dataclass
class LinkFit:
    rigid: np.ndarray          # 3x3 rigid motion of corrected BEV px, new -> older frame
    pitch_rad: float           # the new frame's mount pitch off the calibration
    height_m: float            # and its height off the calibration
    rms_px: float              # residual of the fit


class MountModel:
    """Pitch and height flows of one rectifier's BEV."""

    def __init__(self, camera: CameraModel, rect: Rectifier):
        self.camera, self.rect = camera, rect
        self._nominal = camera.ground_to_undistorted_homography()

    def correction(self, pitch_rad: float, height_m: float) -> np.ndarray:
        """3x3: BEV px of the calibrated view -> BEV px where that ground truly lies."""
        c = self.camera
        moved = CameraModel(c.width, c.height, c.K, c.dist, c.tilt_deg + math.degrees(pitch_rad), c.height_m + height_m)
        P = self.rect.ground_to_bev @ np.linalg.inv(moved.ground_to_undistorted_homography()) @ self._nominal \
            @ self.rect.bev_to_ground
        return P / P[2, 2]

    def flows(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px per rad of pitch and (N, 2) px per metre of height at BEV px ``px``."""
        fp = (apply_h(self.correction(_EPS_RAD, 0.0), px) - px) / _EPS_RAD
        fh = (apply_h(self.correction(0.0, _EPS_M), px) - px) / _EPS_M
        return fp, fh

    def corrected(self, px: np.ndarray, pitch_rad: float, height_m: float) -> np.ndarray:
        fp, fh = self.flows(px)
        return px + pitch_rad * fp + height_m * fh


def fit_link(model: MountModel, src: np.ndarray, dst: np.ndarray, rigid0: np.ndarray,
             ref_pitch_rad: float, ref_height_m: float, prior: MountPrior = MountPrior(),
             iterations: int = 3, free: bool = True) -> LinkFit:
    """Rigid motion plus the new frame's pitch and height from inlier pairs ``src`` -> ``dst``.

    ``dst`` lie in the older frame, whose mount estimate (``ref_*``) corrects them first.
    Gauss-Newton from ``rigid0`` on (angle, tx, ty, pitch, height); the priors enter as rows
    scaled by the keypoint noise, so a link that sees little stretch leaves the mount near zero.
    ``free`` False: the new frame's mount is held at the calibration (only the older frame's
    estimate corrects the pairs), for a frame whose mount is not solved.
    """
    dst_c = model.corrected(dst, ref_pitch_rad, ref_height_m)
    fp, fh = model.flows(src)
    x = np.array([math.atan2(rigid0[1, 0], rigid0[0, 0]), rigid0[0, 2], rigid0[1, 2], 0.0, 0.0])
    wp = prior.point_sigma_px / prior.pitch_sigma_rad
    wh = prior.point_sigma_px / prior.height_sigma_m
    n = len(src)
    for _ in range(iterations):
        c, s = math.cos(x[0]), math.sin(x[0])
        q = src + x[3] * fp + x[4] * fh
        pred = np.stack([c * q[:, 0] - s * q[:, 1] + x[1], s * q[:, 0] + c * q[:, 1] + x[2]], 1)
        r = np.concatenate([(pred - dst_c).ravel(), [wp * x[3], wh * x[4]]])
        J = np.zeros((2 * n + 2, 5))
        J[0:2 * n:2, 0] = -s * q[:, 0] - c * q[:, 1]
        J[1:2 * n:2, 0] = c * q[:, 0] - s * q[:, 1]
        J[0:2 * n:2, 1] = 1.0
        J[1:2 * n:2, 2] = 1.0
        for k, f in ((3, fp), (4, fh)):
            J[0:2 * n:2, k] = c * f[:, 0] - s * f[:, 1]
            J[1:2 * n:2, k] = s * f[:, 0] + c * f[:, 1]
        J[2 * n, 3] = wp
        J[2 * n + 1, 4] = wh
        if not free:
            J[:, 3:] = 0.0
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        x += delta
        if np.abs(delta).max() < 1e-9:
            break
    c, s = math.cos(x[0]), math.sin(x[0])
    q = src + x[3] * fp + x[4] * fh
    pred = np.stack([c * q[:, 0] - s * q[:, 1] + x[1], s * q[:, 0] + c * q[:, 1] + x[2]], 1)
    rms = float(np.sqrt(np.mean(np.sum((pred - dst_c) ** 2, axis=1)))) if n else 0.0
    M = np.array([[c, -s, x[1]], [s, c, x[2]], [0.0, 0.0, 1.0]])
    # far outside the vibration it is not a mount (a bad link): keep it within a few sigma
    lim_p, lim_h = MOUNT_LIMIT_SIGMA * prior.pitch_sigma_rad, MOUNT_LIMIT_SIGMA * prior.height_sigma_m
    return LinkFit(M, float(np.clip(x[3], -lim_p, lim_p)), float(np.clip(x[4], -lim_h, lim_h)), rms)


def keystone_free_link(model: MountModel, src: np.ndarray, dst: np.ndarray, rigid0: np.ndarray,
                       prior: MountPrior = MountPrior()) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of a link with its own keystone taken out, and their rigid motion.

    Pairs located to a fraction of a pixel (vision.register.track) show the two frames' different
    pitch and height; fitted as the new frame's (:func:`fit_link`) and removed from ``src``, a rigid
    fit of the pairs (the adjustment's) keeps the link's rotation without it. The frame itself keeps
    its calibrated mount. Returns (corrected src, rigid 3x3 src -> dst).
    """
    lf = fit_link(model, src, dst, rigid0, 0.0, 0.0, prior, free=True)
    corrected = model.corrected(src, lf.pitch_rad, lf.height_m)
    return corrected, fit_rigid(corrected, dst)


def mounted_rigid_link(model: MountModel, src: np.ndarray, dst: np.ndarray, rigid: np.ndarray,
                       pitch_rad: float, height_m: float, ref_pitch_rad: float,
                       ref_height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A rigid link between two calibrated views (the dense matcher's) with the frames' mounts
    taken out: (rigid, src), ``src`` moved so that the pairs carry the new frame's mount.

    A rigid alignment of the calibrated views keeps the new frame's pitch shift (4-8 mm along the
    road under vibration) in its translation. With the mount known from elsewhere (its keypoints),
    the rotation is kept, the translation is the one between the corrected points, and ``src`` are
    the points whose corrected position that motion takes to the reference's corrected ``dst``."""
    dst_c = model.corrected(dst, ref_pitch_rad, ref_height_m)
    src_c = model.corrected(src, pitch_rad, height_m)
    out = rigid.copy()
    out[:2, 2] = dst_c.mean(0) - rigid[:2, :2] @ src_c.mean(0)
    q = apply_h(np.linalg.inv(out), dst_c)
    # the flows are a few px and smooth: two fixed-point steps invert the correction
    back = q - (model.corrected(q, pitch_rad, height_m) - q)
    back = q - (model.corrected(back, pitch_rad, height_m) - back)
    return out, back
