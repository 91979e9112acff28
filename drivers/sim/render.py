"""Render the virtual road as the distorted, tilted camera sees it from a given pose.

Per-pixel normalised rays are computed once from the camera model; the ground plane is a
homography of them, so each frame costs one ``cv2.perspectiveTransform`` for the sampling
map and a few ``cv2.remap`` calls. Anti-aliasing: a three-level texture pyramid blended per
pixel by that pixel's ground footprint (far rows see 3-4 mm per pixel). Motion blur: the
camera translates forward during the exposure, which is exactly the texture convolved with
a box of length speed x exposure along travel (approximated along x, the heading wander
being a fraction of a degree), applied in texture space so every row gets its own scale.
"""
from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.sim.road import VirtualRoad
from vision.camera_model import CameraModel, camera_axes_in_vehicle, rot_z

LEVELS = 3
MAX_AHEAD_M = 5.0
SKY_BGR = (205, 200, 190)


@dataclass(frozen=True)
class CameraPose:
    x_m: float
    y_m: float
    z_m: float
    heading_rad: float
    pitch_deg: float              # tilt from straight down actually in effect (tilt + vibration)


class _Window:
    """Road sections k0..k1, rows row0..row1 of them, motion-blurred and as a pyramid."""

    def __init__(self, road: VirtualRoad, k0: int, k1: int, row0: int, row1: int, blur_px: float):
        self.k0, self.k1, self.row0, self.row1, self.blur_px = k0, k1, row0, row1, blur_px
        tex = np.concatenate([road.section(k)[0][row0:row1] for k in range(k0, k1 + 1)], axis=1)
        if blur_px >= 0.25:
            n = int(math.ceil(blur_px)) + 1
            kern = np.zeros((1, n), np.float32)
            kern[0, : int(blur_px)] = 1.0
            kern[0, int(blur_px)] = blur_px - int(blur_px)
            kern /= kern.sum()
            # anchor 0: output at x averages [x, x + blur] = where the moving camera looks
            tex = cv2.filter2D(tex, -1, kern, anchor=(0, 0), borderType=cv2.BORDER_REFLECT)
        self.levels = [tex]
        for _ in range(LEVELS - 1):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.col0 = k0 * road.section_cols

    def covers(self, k0: int, k1: int, row0: int, row1: int) -> bool:
        return self.k0 <= k0 and k1 <= self.k1 and self.row0 <= row0 and row1 <= self.row1


class GroundRenderer:
    """Noise-free optical image of the road (texture, blur, vignetting) for a camera pose."""

    def __init__(self, model: CameraModel, road: VirtualRoad, prefetch: bool = True):
        self.model = model
        self.road = road
        # builds the next window (and its road section) while frames render from the current one
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="sim-road-prefetch") if prefetch else None
        self._next: Future | None = None
        rays = model.pixel_rays()
        self._n = np.ascontiguousarray((rays[..., :2] / rays[..., 2:3]).reshape(-1, 1, 2).astype(np.float32))
        self._max_off_axis_deg = float(np.degrees(np.arccos(np.clip(rays[..., 2].min(), -1, 1))))
        # the sky test needs the rays; most mounts never see the horizon (saves 6 MB)
        self._rays = rays.reshape(-1, 3).astype(np.float32) if model.tilt_deg + self._max_off_axis_deg > 80 else None
        # vignetting of a real lens: cos^3 of the off-axis angle, softened
        cos = rays[..., 2].astype(np.float32)
        self.vignette = (0.55 + 0.45 * cos ** 3).astype(np.float32)
        nominal = CameraPose(0.0, 0.0, model.height_m, 0.0, model.tilt_deg)
        self._footprint_x, self._footprint_y, self._level_weights = self._nominal_geometry(nominal)
        self._window: _Window | None = None
        self.current_window: _Window | None = None
        self.last_map: np.ndarray | None = None

    # ---- geometry ------------------------------------------------------------
    def ground_homography(self, pose: CameraPose, col0: int = 0, row0: int = 0) -> np.ndarray:
        """3x3 map from normalised undistorted camera coords to texture px (col - col0, row - row0)."""
        R = rot_z(pose.heading_rad) @ camera_axes_in_vehicle(pose.pitch_deg)
        cx, cy, cz = pose.x_m, pose.y_m, pose.z_m
        A = np.stack([cx * R[2] - cz * R[0], cy * R[2] - cz * R[1], R[2]])
        r = self.road.r_m
        T = np.array([[1 / r, 0, -self.road.x_start_m / r - 0.5 - col0],
                      [0, -1 / r, self.road.width_m / (2 * r) - 0.5 - row0],
                      [0, 0, 1]])
        return T @ A

    def sampling_map(self, pose: CameraPose, col0: int = 0, row0: int = 0) -> np.ndarray:
        """(H, W, 2) float32 texture coordinates (u, v) that every image pixel sees."""
        H = self.ground_homography(pose, col0, row0)
        m = cv2.perspectiveTransform(self._n, H)
        return m.reshape(self.model.height, self.model.width, 2)

    def _nominal_geometry(self, pose: CameraPose):
        m = self.sampling_map(pose).astype(np.float64)
        du = np.linalg.norm(np.gradient(m, axis=1), axis=2)
        dv = np.linalg.norm(np.gradient(m, axis=0), axis=2)
        foot = np.nan_to_num(0.5 * (du + dv), nan=1.0, posinf=4.0)
        level = np.clip(np.log2(np.maximum(foot, 1.0)), 0, LEVELS - 1).astype(np.float32)
        a = np.clip(2.0 - level, 0, 1)          # weight of level 1 against level 2
        b = np.clip(1.0 - level, 0, 1)          # weight of level 0 against (1, 2)
        sky = self._sky_mask(pose)
        ground_u = m[..., 0][~sky] if sky is not None else m[..., 0].ravel()
        ground_v = m[..., 1][~sky] if sky is not None else m[..., 1].ravel()
        r = self.road.r_m
        # near the horizon the footprint runs far ahead; texture there is far below a pixel, so
        # windows stop MAX_AHEAD_M ahead and the rest samples the reflected border
        fx = ((float(ground_u.min()) + 0.5) * r + self.road.x_start_m,
              min((float(ground_u.max()) + 0.5) * r + self.road.x_start_m, MAX_AHEAD_M))
        # seen ground y relative to the camera (row 0 is y = width/2)
        fy = (self.road.width_m / 2 - (float(ground_v.max()) + 0.5) * r,
              self.road.width_m / 2 - (float(ground_v.min()) + 0.5) * r)
        use = [b > 0, (b < 1) & (a > 0), (b < 1) & (a < 1)]
        bands = []
        for u in use:
            rows = np.flatnonzero(u.any(axis=1))
            bands.append((int(rows[0]), int(rows[-1]) + 1) if rows.size else (0, 0))
        return fx, fy, (np.ascontiguousarray(a), np.ascontiguousarray(b), bands)

    def _sky_mask(self, pose: CameraPose) -> np.ndarray | None:
        if pose.pitch_deg + self._max_off_axis_deg < 88.0 or self._rays is None:
            return None
        R = rot_z(pose.heading_rad) @ camera_axes_in_vehicle(pose.pitch_deg)
        dz = self._rays @ R[2]
        return (dz > -math.sin(math.radians(2.0))).reshape(self.model.height, self.model.width)

    # ---- rendering ---------------------------------------------------------------
    def _window_for(self, pose: CameraPose, blur_px: float) -> _Window:
        road = self.road
        far = max(abs(self._footprint_x[0]), abs(self._footprint_x[1]), abs(self._footprint_y[0]),
                  abs(self._footprint_y[1])) + 0.15
        sway = far * abs(math.sin(pose.heading_rad)) + 0.1          # heading turns the footprint
        sec_m = road.section_cols * road.r_m
        lo = pose.x_m + self._footprint_x[0] - sway
        hi = pose.x_m + self._footprint_x[1] + sway + blur_px * road.r_m
        k0 = int(np.clip(math.floor((lo - road.x_start_m) / sec_m), 0, road.n_sections - 1))
        k1 = int(np.clip(math.floor((hi - road.x_start_m) / sec_m), 0, road.n_sections - 1))
        # only the rows the camera can see laterally: half the memory and work on a 3 m road
        y_hi = pose.y_m + self._footprint_y[1] + sway
        y_lo = pose.y_m + self._footprint_y[0] - sway
        r0 = int(np.clip((road.width_m / 2 - y_hi) / road.r_m, 0, road.rows))
        r1 = int(np.clip(math.ceil((road.width_m / 2 - y_lo) / road.r_m), 0, road.rows))
        wnd = self._window
        bq = round(blur_px * 4) / 4
        if wnd is None or not wnd.covers(k0, k1, r0, r1) or wnd.blur_px != bq:
            nxt, self._next = self._next, None
            if nxt is not None and nxt.exception() is None:   # started a metre ago: normally done
                cand = nxt.result()
                if cand.covers(k0, k1, r0, r1) and cand.blur_px == bq:
                    wnd = cand
            # a failed prefetch is rebuilt below, where the same failure raises in the caller
            if wnd is self._window:
                # one section of look-ahead, so a forward drive changes window once per section;
                # rows on a 64-row grid with a margin, so lateral wander does not rebuild
                q = 64
                r0q = max(0, (r0 - q) // q * q)
                r1q = min(road.rows, -(-(r1 + q) // q) * q)
                wnd = _Window(road, k0, min(k1 + 1, road.n_sections - 1), r0q, r1q, bq)
            self._window = wnd
        if self._pool is not None and self._next is None and wnd.k1 + 1 < road.n_sections:
            self._next = self._pool.submit(_Window, road, wnd.k0 + 1, wnd.k1 + 1, wnd.row0, wnd.row1, wnd.blur_px)
        return wnd

    def close(self) -> None:
        """Stop the prefetch thread (waits for a window being built)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._next = None

    def render(self, pose: CameraPose, speed_mps: float = 0.0, exposure_s: float = 0.0,
               motion_blur: bool = True) -> np.ndarray:
        """Optical image (H, W, 3) uint8: texture seen from ``pose``, blurred, anti-aliased."""
        blur_px = abs(speed_mps) * exposure_s / self.road.r_m if motion_blur else 0.0
        wnd = self._window_for(pose, blur_px)
        m = self.sampling_map(pose, wnd.col0, wnd.row0)
        self.current_window, self.last_map = wnd, m      # for light fields sampled the same way
        a, b, bands = self._level_weights
        h, w = self.model.height, self.model.width
        imgs = []
        for lvl, (r0, r1) in enumerate(bands):
            img = np.zeros((h, w, 3), np.uint8)
            if r1 > r0:
                # cv2.pyrDown centres level-l pixel i on level-0 pixel i * 2**l (a symmetric
                # kernel on the even pixels), so the coordinates scale with no offset; the
                # pixel-area convention (+0.5 * scale - 0.5) put far rows 0.5-1.5 mm behind and
                # left of where the camera looks: a lateral drift of the stitched track (issue 12)
                ml = m[r0:r1] * (0.5 ** lvl) if lvl else m[r0:r1]
                # fixed-point maps: remap runs about twice as fast as with float maps
                m1, m2 = cv2.convertMaps(ml, None, cv2.CV_16SC2)
                img[r0:r1] = cv2.remap(wnd.levels[lvl], m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            imgs.append(img)
        # rows that see beyond level 0 are blended; the rest are level 0 as rendered
        r_mix = min((r0 for r0, r1 in bands[1:] if r1 > r0), default=h)
        out = imgs[0]
        if r_mix < h:
            sl = slice(r_mix, max(r1 for _, r1 in bands[1:]))
            mixed = cv2.blendLinear(imgs[1][sl], imgs[2][sl], a[sl], 1.0 - a[sl])
            out[sl] = cv2.blendLinear(imgs[0][sl], mixed, b[sl], 1.0 - b[sl])
        sky = self._sky_mask(pose)
        if sky is not None:
            out[sky] = SKY_BGR
        return out
