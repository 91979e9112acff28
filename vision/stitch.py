"""The stitching pipeline, one frame at a time (issue 3):

    enhance -> undistort + rectify -> register -> blend -> adjust -> georef

:class:`Stitcher` is used on board (``vision.onboard``) and offline (``rover stitch``); both
feed it frames with their odometry distance. Outputs are the ``strip/`` files of docs/strip.md.
Frames that cannot be used are skipped or placed by odometry and always flagged.
"""
from __future__ import annotations

import csv
import math
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from core.config import StitchConfig
from core.errors import VisionError
from vision import georef, ladder
from vision.blend import BlendParams, FrontierBlender
from vision.camera_model import CameraModel
from vision.chain_window import ChainWindow, WindowFrame
from vision.enhance import EnhanceParams, enhance
from vision.frame_quality import FrameQuality
from vision.gyro_fusion import GyroFusion
from vision.ladder import MIN_REGISTER_OVERLAP, RUNGS, WIDE_SEARCH
from vision.mount import MountModel, MountPrior, fit_link, keystone_free_link, mounted_rigid_link
from vision.placements import Placement, PlacementLog
from vision.rectify import Rectifier
from vision.register import Features, Registrar, RegisterParams, apply_h, track
from vision.strip_store import STRIP_DIR, StripStore
from vision.types import StripStretch
from vision.weak_texture import DenseParams, register_dense

KEYFRAME_MIN_OVERLAP = 0.25     # share of the footprint length the next frame must share with the keyframe
# the keyframe-to-keyframe link carries the chain's heading: it is registered again on finer
# keypoints (more of them, at a higher resolution) seeded by the first match; ~2x less rotation noise
FINE_SCALE = 0.7
FINE_FEATURES = 2000
FINE_RADIUS_PX = 10.0
LINK_POINTS = 60                # inlier pairs a link keeps for the bundle adjustment
FINE_LINK_POINTS = 400          # the fine link's (it carries the chain's heading)
TRACK_LINK_POINTS = 1500         # a tracked link's (stitch.keyframe_link_track_px): all of them, it holds the heading alone
FINE_LINK_WEIGHT = 1.0 / 0.57   # its keypoints are located ~register_scale / FINE_SCALE as noisily
# weak texture (a keyframe link with < 3 * min_inliers keypoint inliers): the few low-contrast
# keypoints are located to ~1 px and their links carry 1-2 mrad of rotation error each; the dense
# matcher over the whole overlap carries 0.2-0.4 mrad up to ~0.2 m (bench/RESULTS.md, session 7), so
# such frames link densely to the keyframe, which moves on only at this share of the footprint
WEAK_KEYFRAME_TRAVEL = 0.4
# a gyro (the heading passed to add, with Stitcher(gyro_sigma_rad=...)): vision.gyro_fusion
MOUNT_STEP_FRAMES = 15          # the motion per frame that gates the mount solve and fine link: median of this many
DebugHook = Callable[[str, int, np.ndarray], None]     # (stage, frame index, image)


@dataclass
class _Ref:
    """The last frame the chain stands on."""
    index: int
    t_ns: int
    odo_m: float
    heading_rad: float
    H: np.ndarray                # rigid placement of the (mount-corrected) BEV in the strip
    features: Features
    by_image: bool = True        # placed by image registration (not odometry)
    fine: Features | None = None # finer keypoints, keyframes only (FINE_SCALE)
    gray: np.ndarray | None = None  # its BEV, keyframes only, while keyframe links are tracked
    pitch_rad: float = 0.0       # mount estimate (vision.mount)
    height_m: float = 0.0


class Stitcher:
    def __init__(self, cfg: StitchConfig, camera: CameraModel, bundle_dir: str | Path,
                 on_stretch: Callable[[StripStretch], None] | None = None,
                 on_seam: Callable[[Placement], None] | None = None,
                 debug: DebugHook | None = None, strip_dirname: str = STRIP_DIR,
                 gyro_sigma_rad: float | None = None):
        """``gyro_sigma_rad``: the heading passed to :meth:`add` is a gyro's, with this white noise
        per reading; its rotation between frames is then fused in the adjustment (None: not a gyro)."""
        self.cfg = cfg
        self.camera = camera
        self.rect = Rectifier(camera, cfg.mm_per_px, cfg.footprint_far_m, cfg.half_width_m)
        self.enhance_params = EnhanceParams(cfg.enhance_sigma_px, cfg.enhance_sharpen)
        px_per_mm = 1.0 / cfg.mm_per_px
        dense_scale = min(DenseParams.scale, cfg.register_scale)      # a view reduced from the keypoints' one
        self.registrar = Registrar(RegisterParams(
            scale=cfg.register_scale, n_features=cfg.sift_features, min_inliers=cfg.min_inliers,
            search_radius_px=max(20.0, 1.6 * cfg.max_disagreement_mm * px_per_mm),
            max_disagreement_px=cfg.max_disagreement_mm * px_per_mm,
            dense_scale=dense_scale))
        self.mount = MountModel(camera, self.rect)
        self.mount_prior = MountPrior()
        self.fine = Registrar(RegisterParams(
            scale=max(cfg.register_scale, FINE_SCALE), n_features=max(cfg.sift_features, FINE_FEATURES),
            min_inliers=cfg.min_inliers, search_radius_px=FINE_RADIUS_PX, max_disagreement_px=FINE_RADIUS_PX))
        self.store = StripStore.create(bundle_dir, cfg.mm_per_px, cfg.tile_px, cfg.cache_tiles, strip_dirname)
        self.blender = FrontierBlender(self.store, BlendParams(cfg.blend_sigma_px, cfg.pyramid_levels))
        self.on_stretch, self.on_seam, self.debug = on_stretch, on_seam, debug
        s = cfg.mm_per_px / 1000.0
        fp = self.rect.footprint
        c0 = int(round((max(cfg.paint_near_m, fp.x_near_m) - fp.x_near_m) / s))
        c1 = int(round((min(cfg.paint_far_m, fp.x_far_m) - fp.x_near_m) / s))
        if c1 - c0 < 10:
            raise VisionError(f"paint window {cfg.paint_near_m}-{cfg.paint_far_m} m is outside the footprint "
                              f"{fp.x_near_m:.3f}-{fp.x_far_m:.3f} m")
        self.paint_cols = (c0, c1)
        self.centre_px = (self.rect.width / 2, self.rect.height / 2)
        # strip px = BEV px of frame 0 shifted so the run origin sits at strip (0, 0)
        o = self.rect.origin_bev
        self.H0 = np.array([[1.0, 0, -o[0]], [0, 1.0, -o[1]], [0, 0, 1.0]])
        self._ref: _Ref | None = None          # keyframe
        self._last: _Ref | None = None         # newest frame with features
        self._good: _Ref | None = None         # newest frame placed by image registration
        self._odo_prev: float | None = None    # odometry of the previous frame (measured motion)
        self._steps: deque[float] = deque(maxlen=MOUNT_STEP_FRAMES)   # recent motion per frame, m
        # frames registered to the current keyframe since it became one (stitch.cross_links); only the
        # adjustment window's can be linked, so no more are kept (each holds its keypoints)
        self._between: deque[_Ref] = deque(maxlen=cfg.ba_window)
        self._footprint_m = self.rect.footprint.x_far_m - self.rect.footprint.x_near_m
        self._keyframe_travel_m = self._footprint_m * (1.0 - KEYFRAME_MIN_OVERLAP)
        self._dense_params = DenseParams(scale=dense_scale, max_disagreement_px=WIDE_SEARCH * cfg.max_disagreement_mm * px_per_mm)
        self._weak_params = DenseParams(scale=dense_scale, max_disagreement_px=cfg.max_disagreement_mm * px_per_mm,
                                        keystone=cfg.mount_solve and cfg.dense_link_mount)
        self._weak_travel_m = self._footprint_m * WEAK_KEYFRAME_TRAVEL
        self._weak_inliers = cfg.weak_link_inliers or 3 * cfg.min_inliers
        self.rungs = {k: 0 for k in ("first",) + RUNGS + ("skipped",)}
        self.last_registration = None
        self._last_t_ns: int | None = None
        self._last_index: int | None = None
        self._odo_k = 1.0                                    # strip px per odometry px, learnt
        self.quality = FrameQuality()
        self._resid = deque(maxlen=30)
        # the strip's rotation sense against the heading's (the BEV's v axis points to the right)
        R = self.rect.ground_to_bev @ np.array([[math.cos(1e-3), -math.sin(1e-3), 0], [math.sin(1e-3), math.cos(1e-3), 0],
                                                [0, 0, 1.0]]) @ self.rect.bev_to_ground
        self._gyro_sign = 1.0 if math.atan2(R[1, 0], R[0, 0]) > 0 else -1.0
        self.gyro = None if gyro_sigma_rad is None else \
            GyroFusion(gyro_sigma_rad, self._gyro_sign, self.mount_prior.point_sigma_px)
        self.chain = ChainWindow(cfg, self.mount, self.mount_prior, self.gyro, self.centre_px)
        self._traj: list[tuple[int, int, float, float]] = []   # index, t_ns, u, v (strip px)
        self._odo_first: float | None = None
        self._odo_last = 0.0
        self._frontier_u: float | None = None
        self._stretch_u: int | None = None
        self._stretch_count = 0
        self._n = 0
        self.counts = {"frames": 0, "placed": 0, "painted": 0, "fallback": 0, "skipped": 0, "seams": 0}
        self.scale = georef.ScaleEstimate(1.0, 0.0, 0.0, 0.0)
        self._placements = PlacementLog(self.store.root / "placements.csv")
        self._closed = False

    # ---- the table of contents ----------------------------------------------
    def add(self, index: int, t_ns: int, image: np.ndarray | None, odo_distance_m: float,
            heading_rad: float = 0.0, problem: str = "", flag: str = "") -> Placement:
        """Stitch one frame. ``image`` None (with ``problem``) records a skipped frame; ``flag`` is
        a remark on the frame's inputs (e.g. extrapolated odometry) put into its placement reason."""
        if self._closed:
            raise VisionError("stitcher is closed")
        self.counts["frames"] += 1
        if image is None:
            return self._record(Placement(index, t_ns, None, reason=(flag + "; " if flag else "") + (problem or "no image")))
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            return self._record(Placement(index, t_ns, None, reason=f"timestamp out of order ({t_ns} after {self._last_t_ns})"))
        if image.shape[:2] != (self.camera.height, self.camera.width):
            return self._record(Placement(index, t_ns, None, reason=f"frame size {image.shape[1]}x{image.shape[0]} "
                                          f"differs from camera.yaml {self.camera.width}x{self.camera.height}"))
        note = flag + "; " if flag else ""
        if self._last_index is not None and index != self._last_index + 1:
            note += f"gap of {index - self._last_index - 1} frame(s) before this one; "
        self._last_t_ns, self._last_index = t_ns, index
        if self.gyro is not None:
            self.gyro.read(heading_rad)
        if self._odo_first is None:
            self._odo_first = odo_distance_m
        self._odo_last = odo_distance_m

        enhanced = enhance(image, self.enhance_params)                       # 1 enhance
        self._hook("enhanced", index, enhanced)
        bev = self.rect.warp(enhanced)                                       # 2+3 undistort + rectify
        gray = cv2.cvtColor(bev, cv2.COLOR_BGR2GRAY)
        self._hook("bev", index, bev)
        problem = self.quality.check(gray)                                  # (check)
        feats = self.registrar.detect(gray) if not problem else None
        pl = self._place(index, t_ns, odo_distance_m, heading_rad, feats, problem, note, gray)   # 4 register
        self._odo_prev = odo_distance_m
        if pl.H is not None and not problem:
            self._paint(pl, bev)                                             # 5 blend
        self._n += 1
        if self.cfg.ba_every and self._n % self.cfg.ba_every == 0:
            self._adjust()                                                   # 6 adjust
        self._record(pl)
        if self._n % self.cfg.flush_every == 0:
            self.flush()                                                     # 7 georef + persist
        return pl

    # ---- steps ------------------------------------------------------------------
    def _hook(self, stage: str, index: int, img: np.ndarray) -> None:
        if self.debug is not None:
            self.debug(stage, index, img)

    def _predicted(self, ref: _Ref, odo_m: float, heading_rad: float) -> np.ndarray:
        """Odometry-predicted motion new BEV px -> ref BEV px."""
        d = (odo_m - ref.odo_m) * self._odo_k
        dphi = (heading_rad - ref.heading_rad + math.pi) % (2 * math.pi) - math.pi   # across +-pi
        M = np.array([[math.cos(dphi), -math.sin(dphi), d * math.cos(dphi / 2)],
                      [math.sin(dphi), math.cos(dphi), d * math.sin(dphi / 2)], [0, 0, 1.0]])
        return self.rect.ground_to_bev @ M @ self.rect.bev_to_ground

    def _overlap(self, ref: _Ref, odo_m: float) -> float:
        """Share of the footprint length a frame at ``odo_m`` shares with ``ref`` (odometry-predicted)."""
        return 1.0 - abs(odo_m - ref.odo_m) * self._odo_k / self._footprint_m

    def _place(self, index, t_ns, odo_m, heading_rad, feats, problem, note, gray=None) -> Placement:
        ref = self._ref
        gyro_rad = None if self.gyro is None else self.gyro.now_rad      # this frame's gyro heading
        if ref is None:
            if feats is None:
                return Placement(index, t_ns, None, reason=note + (problem or "no features") + "; waiting for a usable first frame",
                                 rung="skipped")
            H = self.H0.copy()
            self._ref = self._last = self._good = _Ref(index, t_ns, odo_m, heading_rad, H, feats, fine=self._fine(gray, True),
                                                       gray=self._keep_gray(gray, True))
            self.chain.append(WindowFrame(index, t_ns * 1e-9, H, gyro_rad=gyro_rad, mount_free=self.cfg.mount_solve,
                                          keyframe=True))
            return Placement(index, t_ns, H, inliers=len(feats.xy), rung="first")
        cands, near = ladder.candidates(ref, self._good, self._last, odo_m, lambda r: self._overlap(r, odo_m))
        climb = ladder.climb(self.registrar, feats, cands, near, lambda r: self._predicted(r, odo_m, heading_rad),
                             self.centre_px, self._dense_params)                 # rungs 1-4
        if climb.last is not None:
            self.last_registration = climb.last     # for benchmarks and debugging
        why = climb.why
        placed = climb.placed
        # keyframes by overlap: the keyframe moves on at the preferred baseline (keyframe_m: fewer
        # links, less drift) or earlier when the next frame (at the measured motion) would share
        # too little of the footprint with it; a fallback frame becomes one only when no
        # image-placed frame will overlap the next frame
        promote = fine_link = refined = False
        fine = None
        pitch = height = 0.0
        if placed is not None:
            rung, r, T, inliers, src, dst = placed.name, placed.ref, placed.rigid, placed.inliers, placed.src, placed.dst
            fallback, reason = False, note + (f"{rung} after {why}" if why else "")
            if rung in ("keyframe", "previous"):
                d_odo = (odo_m - r.odo_m) * 1000.0 / self.cfg.mm_per_px
                if d_odo > 5:   # learn the odometry scale error, so the search window stays tight
                    moved = float(np.linalg.norm(apply_h(T, np.array([self.centre_px])) - np.array([self.centre_px])))
                    self._odo_k = float(np.clip(0.9 * self._odo_k + 0.1 * moved / d_odo, 0.9, 1.1))
        step = max(0.0, (odo_m - self._odo_prev) * self._odo_k) if self._odo_prev is not None else 0.0
        per_kf = self._frames_per_keyframe(step)
        gate = per_kf >= self.cfg.chain_min_frames_per_keyframe       # the fine link applies at this motion
        solve = self.cfg.mount_solve and per_kf >= self.cfg.mount_min_frames_per_keyframe
        kf = self._ref
        travelled = abs(odo_m - kf.odo_m) * self._odo_k
        if placed is not None:
            # few keypoint inliers: the overlap is getting thin, move on; a frame the lighting-robust
            # or dense rung had to place is a poor reference: the good keyframe stays while in view
            weak = rung in ("keyframe", "previous") and inliers < self._weak_inliers
            weak_dense = keystone = False
            kp_link = None
            d = None
            if weak and travelled <= self._weak_travel_m:
                # weak texture: promoting every such frame made 0.05 m links of 1-2 mrad each;
                # link it densely to the keyframe and move the keyframe on only when that runs out
                d = self._dense_link(feats, kf, np.linalg.inv(kf.H) @ r.H @ T)
                if d is not None:
                    kp_link = (r, T, src, dst)
                    reason = note + f"weak texture ({inliers} keypoint inliers): dense link to keyframe {kf.index}" + \
                        (f" after {why}" if why else "")
                    rung, r, T, inliers, src, dst = "dense", kf, d.rigid, len(d.src), d.src, d.dst
                    weak, weak_dense = travelled + step > self._weak_travel_m, True
            promote = (travelled >= self.cfg.keyframe_m or travelled + step > self._keyframe_travel_m or weak
                       or self._overlap(kf, odo_m) < MIN_REGISTER_OVERLAP)
            if weak_dense and solve and d.src_keystone is not None:
                src, keystone = d.src_keystone, True        # the mount from its keystone (dense_link_mount)
            if promote and not weak_dense and r.fine is not None and (fine := self._fine(gray, gate)) is not None:
                fr = self.fine.register(fine, r.fine, T, self.centre_px)
                if fr.ok:
                    T, inliers, src, dst = fr.rigid, fr.inliers, fr.src, fr.dst
                    fine_link = True
            dense_track = weak_dense and promote and self.cfg.dense_keyframe_track
            if promote and r.gray is not None and (dense_track or (not weak_dense and (
                    fine_link or (not gate and self.cfg.keyframe_link_track_ungated)))):
                # the tracked link, seeded by the fine link, or below the fine link's gate
                # (keyframe_link_track_ungated) by the keyframe match itself, or for a dense-linked new
                # keyframe (dense_keyframe_track) by the dense match: corners tracked by patch alignment
                # converge from a pixel or two, and as real pairs they carry the frame's mount
                s2, d2 = track(gray, r.gray, T, self.cfg.keyframe_link_track_px)
                floor = self.cfg.dense_keyframe_track_min_pairs if dense_track else 0
                if len(s2) >= max(self.cfg.min_inliers, floor):
                    src, dst, refined = s2, d2, True
            # keypoint pairs: the rigid motion with this frame's mount pitch and height (or with
            # the mount held, against an older frame whose mount was solved)
            if (rung != "dense" or keystone or (dense_track and refined)) and (solve or r.pitch_rad or r.height_m):
                lf = fit_link(self.mount, src, dst, T, r.pitch_rad, r.height_m, self.mount_prior, free=solve)
                T, pitch, height = lf.rigid, lf.pitch_rad, lf.height_m
            elif weak_dense and solve and self.cfg.dense_link_keypoint_mount and len(kp_link[2]) >= self.cfg.min_inliers:
                r_kp, T_kp, s_kp, d_kp = kp_link
                lf = fit_link(self.mount, s_kp, d_kp, T_kp, r_kp.pitch_rad, r_kp.height_m, self.mount_prior)
                pitch, height = lf.pitch_rad, lf.height_m
                T, src = mounted_rigid_link(self.mount, src, dst, T, pitch, height, r.pitch_rad, r.height_m)
            elif refined:
                # tracked pairs show the link's own keystone: taken out of this link's pairs only
                src, T = keystone_free_link(self.mount, src, dst, T, self.mount_prior)
        else:
            # rung 5: odometry plus heading, from the newest placed frame
            rung, r, inliers, src = "odometry", self._last, 0, None
            T = self._predicted(r, odo_m, heading_rad)
            fallback, reason = True, note + (problem or "registration rejected: " + why)
        H = r.H @ T
        H /= H[2, 2]
        paint = H @ self.mount.correction(pitch, height) if (pitch or height) else H
        win = WindowFrame(index, t_ns * 1e-9, H, pitch_rad=pitch, height_m=height,
                          gyro_rad=gyro_rad, mount_free=solve)
        if src is not None:
            # the keyframe-to-keyframe link carries the chain's heading: all its pairs, at their
            # precision, so the adjustment refines the leaves without blurring the chain
            points = TRACK_LINK_POINTS if refined else FINE_LINK_POINTS if fine_link else LINK_POINTS
            win.links.append(self.chain.link(r.index, src, dst, points, FINE_LINK_WEIGHT if fine_link else 1.0))
        self.chain.append(win)
        if feats is None:
            return Placement(index, t_ns, H, fallback=True, reason=reason, rung=rung)
        new = _Ref(index, t_ns, odo_m, heading_rad, H, feats, by_image=placed is not None,
                   pitch_rad=pitch, height_m=height)
        if placed is not None:
            if promote:
                new.fine = fine if fine is not None else self._fine(gray, gate)
                new.gray = self._keep_gray(gray, gate)
                if self.cfg.cross_links:
                    self._cross_link(new, win, kf)
                self._ref = new
                self.chain.mark_keyframe()
                self._between.clear()
            elif rung == "keyframe" and r is kf and self.cfg.cross_links:
                if self.cfg.cross_links_tracked:       # tracked where the keyframe link is
                    new.gray = self._keep_gray(gray, gate)
                self._between.append(new)
            self._good = new
        else:
            good = self._good if self._good is not None else kf
            if (1.0 - (abs(odo_m - good.odo_m) * self._odo_k + step) / self._footprint_m) < MIN_REGISTER_OVERLAP:
                new.fine, new.gray = self._fine(gray, gate), self._keep_gray(gray, gate)
                self._ref = new
                self.chain.mark_keyframe()
        self._last = new
        return Placement(index, t_ns, paint, inliers=inliers, fallback=fallback, reason=reason, rung=rung,
                         pose=H, pitch_rad=pitch, height_m=height)

    def _cross_link(self, new: _Ref, win: WindowFrame, old_kf: _Ref) -> None:
        """Link a new keyframe also to the frames between it and the old keyframe.

        The keyframe-to-keyframe link shares only a quarter of the footprint, so its rotation is the
        chain's weakest; a frame half way shares ~60 % with each keyframe, and its two links are a
        second, independent measure of the rotation between them (the adjustment weighs all three).
        The frames that overlap both keyframes most are used, ``cross_links`` of them. With
        stitch.cross_links_tracked, where both frames kept their BEV (where the keyframe link is
        tracked), the links' corners are tracked as the keyframe link's are: keypoint links were too
        coarse to be a second measure (Stitching, session 17)."""
        # only frames the adjustment window still holds: a link out of it would cut the window short
        inside = self.chain.inside()
        scored = sorted((f for f in self._between if f.index in inside),
                        key=lambda f: -min(self._overlap(old_kf, f.odo_m), self._overlap(f, new.odo_m)))
        for f in scored[:self.cfg.cross_links]:
            if self._overlap(f, new.odo_m) < MIN_REGISTER_OVERLAP or f.features is None:
                continue
            reg = self.registrar.register(new.features, f.features, np.linalg.inv(f.H) @ new.H, self.centre_px)
            if not reg.ok:
                continue
            if self.cfg.cross_links_tracked and new.gray is not None and f.gray is not None:
                s2, d2 = track(new.gray, f.gray, reg.rigid, self.cfg.keyframe_link_track_px)
                if len(s2) >= self.cfg.min_inliers:
                    win.links.append(self.chain.link(f.index, s2, d2, TRACK_LINK_POINTS, 1.0))
                    continue
            win.links.append(self.chain.link(f.index, reg.src, reg.dst, LINK_POINTS, 1.0))

    def _frames_per_keyframe(self, step_m: float) -> float:
        """Frames per keyframe at the measured motion (the median of the recent steps; inf standing
        still). The fine link and the mount solve each apply only above their own floor: with too few
        frames, each frame's pitch or a keyframe's fine pairs are held by too few links
        (bench/RESULTS.md, Stitching)."""
        self._steps.append(step_m)
        per_frame = float(np.median(self._steps))
        spacing = min(self.cfg.keyframe_m, self._keyframe_travel_m)
        return math.inf if per_frame <= 0.0 else spacing / per_frame

    def _dense_link(self, feats: Features, kf: _Ref, predicted: np.ndarray):
        """The dense matcher's motion new -> keyframe near ``predicted`` (the keypoint link), or None."""
        dn, do = self.registrar.dense_view(feats), self.registrar.dense_view(kf.features)
        if dn is None or do is None:
            return None
        d = register_dense(dn, do, predicted, self.centre_px, self._weak_params)
        return d if d.ok else None

    def _fine(self, gray: np.ndarray | None, gate: bool) -> Features | None:
        """Finer keypoints of a keyframe (StitchConfig.fine_keyframe_link) while ``gate`` (enough frames
        per keyframe) holds, else None."""
        return self.fine.detect(gray) if gray is not None and self.cfg.fine_keyframe_link and gate else None

    def _keep_gray(self, gray: np.ndarray | None, gate: bool) -> np.ndarray | None:
        """A keyframe's BEV, kept only while its keyframe link is to be tracked (keyframe_link_track_px):
        after the fine link while ``gate`` holds, or below the gate with keyframe_link_track_ungated."""
        if not self.cfg.keyframe_link_track_px:
            return None
        return gray if (self.cfg.fine_keyframe_link and gate) or (self.cfg.keyframe_link_track_ungated and not gate) else None

    def _paint(self, pl: Placement, bev: np.ndarray) -> None:
        c0, c1 = self.paint_cols
        u_min = None if self._frontier_u is None else self._frontier_u - 4 * self.cfg.blend_sigma_px - 4
        res = self.blender.paint(bev, pl.H, self.paint_cols, u_min)
        if res.bbox is None:
            return
        pl.painted = True
        far = apply_h(pl.H, np.array([[c1, 0], [c1, self.rect.height - 1]], dtype=np.float64))[:, 0].min()
        self._frontier_u = far if self._frontier_u is None else max(self._frontier_u, far)
        if np.isfinite(res.seam_residual):
            med = float(np.median(self._resid)) if len(self._resid) >= 5 else None
            if med is not None and res.seam_residual > max(12.0, 2.5 * med):
                pl.fallback = True
                pl.reason = (pl.reason + "; " if pl.reason else "") + \
                    f"photometric step at seam ({res.seam_residual:.0f} vs median {med:.0f}: shadow or occluder?)"
            else:
                self._resid.append(res.seam_residual)
        near = apply_h(pl.H, np.array([[c0, 0], [c0, self.rect.height - 1]], dtype=np.float64))[:, 0].min()
        self._emit_stretches(int(math.floor(near)) - 2, pl.t_ns)

    def _adjust(self) -> None:
        win = self.chain.adjust()
        if not win:
            return
        adjusted = {w.index: w for w in win}
        for r in (self._ref, self._last, self._good):
            if r is not None and r.index in adjusted:
                w = adjusted[r.index]
                r.H, r.pitch_rad, r.height_m = w.H, w.pitch_rad, w.height_m
        # trajectory points of adjusted frames follow their poses
        for k in range(len(self._traj) - 1, max(-1, len(self._traj) - len(win) - 1), -1):
            idx, t, _, _ = self._traj[k]
            if idx in adjusted:
                u, v = apply_h(adjusted[idx].H, self.rect.origin_bev[None, :2])[0]
                self._traj[k] = (idx, t, float(u), float(v))

    def _emit_stretches(self, done_u: int, t_ns: int, final: bool = False) -> None:
        if self.on_stretch is None:
            return
        u0, v0, u1, v1 = self.store.extent
        start = u0 if self._stretch_u is None else self._stretch_u
        while True:
            end = min(start + self.cfg.stretch_px, done_u) if not final else min(start + self.cfg.stretch_px, u1)
            if end <= start or (not final and end - start < self.cfg.stretch_px):
                break
            img, valid = self.store.read_region(start, v0, end, v1)
            self.on_stretch(StripStretch(self._stretch_count, start, v0, img, valid, self.cfg.mm_per_px,
                                         self.store.pixel_to_run, t_ns))
            self._stretch_count += 1
            start = end
        self._stretch_u = start

    def _record(self, pl: Placement) -> Placement:
        if pl.H is None:
            self.counts["skipped"] += 1
            pl.rung = "skipped"
        else:
            self.counts["placed"] += 1
            u, v = apply_h(pl.H if pl.pose is None else pl.pose, self.rect.origin_bev[None, :2])[0]
            self._traj.append((pl.index, pl.t_ns, float(u), float(v)))
        self.rungs[pl.rung] = self.rungs.get(pl.rung, 0) + 1
        self.counts["painted"] += int(pl.painted)
        self.counts["fallback"] += int(pl.fallback)
        if pl.fallback or pl.H is None:
            self.counts["seams"] += 1
            if self.on_seam is not None:
                self.on_seam(pl)
        self._placements.write(pl)
        return pl

    # ---- georef + persistence ---------------------------------------------------------
    def _georef(self) -> None:
        s = self.cfg.mm_per_px / 1000.0
        pts = np.array([(u * s, -v * s) for _, _, u, v in self._traj]) if self._traj else np.zeros((0, 2))
        odo = (self._odo_last - self._odo_first) if self._odo_first is not None else 0.0
        self.scale = georef.fuse_scale(georef.path_length(pts), odo, self.cfg.odometry_scale_sigma,
                                       self.cfg.bev_scale_sigma)
        self.store.set_mapping(georef.mapping_for(self.cfg.mm_per_px, self.scale, self.store.extent[2]))

    def trajectory_m(self) -> np.ndarray:
        """(N, 4): index, t_ns, x_m, y_m of every placed frame in the run frame."""
        if not self._traj:
            return np.zeros((0, 4))
        arr = np.array(self._traj, dtype=np.float64)
        xy = self.store.pixel_to_run(arr[:, 2:4])
        return np.concatenate([arr[:, :2], xy], axis=1)

    def flush(self) -> None:
        self._georef()
        self.store.info = {"counts": dict(self.counts), "rungs": dict(self.rungs), "scale": self.scale.to_dict(),
                           "footprint": vars(self.rect.footprint), "bev_size": [self.rect.width, self.rect.height],
                           "paint_cols": list(self.paint_cols)}
        self.store.flush()
        tmp = self.store.root / ".trajectory.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["index", "t_ns", "x_m", "y_m"])
            for idx, t, x, y in self._traj_rows():
                w.writerow([idx, t, f"{x:.6f}", f"{y:.6f}"])
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.store.root / "trajectory.csv")

    def _traj_rows(self):
        for row in self.trajectory_m():
            yield int(row[0]), int(row[1]), float(row[2]), float(row[3])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
            if self.store.extent[2] > self.store.extent[0]:
                self._emit_stretches(self.store.extent[2], self._last_t_ns or 0, final=True)
        finally:
            self.store.close()
            self._placements.close()

    def __enter__(self) -> "Stitcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
