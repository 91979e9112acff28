"""The chain's adjustment window: the last ``ba_window`` frames (or, with ``ba_window_keyframes``,
back to that many keyframes), their links, and the windowed
bundle adjustment over them (step 6 of vision.stitch; the solver is vision.bundle_adjust).

Each frame holds the links it was registered by (to an older frame), with their keypoint pairs
and mount flows. An adjustment starts at a frame whose later links all stay inside the window,
refines poses (and mounts where solved), fuses a gyro's rotation priors when there is one, and is
refused when it would move a frame by more than ``MAX_MOVE_PX`` (a correction that large is not a
refinement: the registrations are kept).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from core.config import StitchConfig
from vision.bundle_adjust import Link, adjust_window, adjust_window_mounts
from vision.gyro_fusion import GyroFusion
from vision.mount import MountModel, MountPrior

MOUNT_HOLD = 100.0              # prior weight, times the vibration prior's, of a mount that is not solved
MAX_MOVE_PX = 10.0              # an adjustment that moves a frame further is refused
MAX_WINDOW_FRAMES = 60          # stitch.ba_window_keyframes reaches back this far at most (its cost)


@dataclass
class WindowFrame:
    index: int
    t_s: float
    H: np.ndarray
    links: list = field(default_factory=list)    # (older index, src, dst, flows at src, flows at dst, weight)
    pitch_rad: float = 0.0                       # mount estimate (vision.mount), refined by the adjustment
    height_m: float = 0.0
    gyro_rad: float | None = None                # the gyro's heading (unwrapped, in strip rotation sense)
    mount_free: bool = False                     # its mount is solved (else held at the calibration)
    keyframe: bool = False                       # later frames register to it


class ChainWindow:
    def __init__(self, cfg: StitchConfig, mount: MountModel, mount_prior: MountPrior, gyro: GyroFusion | None,
                 pivot_px: tuple[float, float]):
        self.cfg, self.mount, self.mount_prior, self.gyro, self.pivot_px = cfg, mount, mount_prior, gyro, pivot_px
        self.frames: deque[WindowFrame] = deque(maxlen=max(cfg.ba_window, MAX_WINDOW_FRAMES))

    def append(self, frame: WindowFrame) -> None:
        self.frames.append(frame)
        # the last ba_window frames, or back to the ba_window_keyframes-th last keyframe where that is more
        keep = self.cfg.ba_window_keyframes
        later = sum(w.keyframe for w in self.frames) - self.frames[0].keyframe if keep else 0
        while len(self.frames) > self.cfg.ba_window and (keep == 0 or later >= keep):
            self.frames.popleft()
            later -= self.frames[0].keyframe        # the new oldest frame no longer counts as a later one

    def mark_keyframe(self) -> None:
        """The newest frame became the keyframe."""
        if self.frames:
            self.frames[-1].keyframe = True

    def inside(self) -> set[int]:
        """Indices a new link may reach without cutting the next adjustment short (all but the oldest)."""
        return {w.index for w in list(self.frames)[1:]}

    def link(self, older_index: int, src: np.ndarray, dst: np.ndarray, points: int, weight: float) -> tuple:
        """A link for WindowFrame.links: up to ``points`` of the inlier pairs, spread evenly, with
        their mount flows."""
        sel = np.linspace(0, len(src) - 1, min(len(src), points)).astype(int)
        a, b = src[sel], dst[sel]
        return older_index, a, b, np.stack(self.mount.flows(a), -1), np.stack(self.mount.flows(b), -1), weight

    def adjust(self) -> list[WindowFrame]:
        """Adjust the window in place; returns the frames whose poses changed (oldest first), or []."""
        win = list(self.frames)
        # start the window at a frame whose later links all stay inside it: a frame tied only to a
        # keyframe outside would be held by the smoothness term alone (a near-free gauge)
        while True:
            pos = {w.index: k for k, w in enumerate(win)}
            outside = [k for k, w in enumerate(win) if k > 0 and any(lk[0] not in pos for lk in w.links)]
            if not outside:
                break
            win = win[max(outside):]
        if len(win) < 3:
            return []
        links = [Link(k, pos[j], src, dst, fs, fd, wt) for k, w in enumerate(win) for (j, src, dst, fs, fd, wt) in w.links
                 if j in pos]
        if not links:
            return []
        mp = self.mount_prior
        times = np.array([w.t_s for w in win])
        priors = self.gyro.priors(win, links) if self.gyro is not None else None
        if any(w.mount_free for w in win):
            # frames whose mount is not solved are held at the calibration by a stiff prior
            free = np.array([[1.0, 1.0] if w.mount_free else [MOUNT_HOLD, MOUNT_HOLD] for w in win])
            base = np.array([mp.point_sigma_px / mp.pitch_sigma_rad, mp.point_sigma_px / mp.height_sigma_m])
            # the frames' own priors hold their mean with base * sqrt(n); the common offset needs more
            hold = self.cfg.mount_mean_hold
            mean_w = tuple(hold * np.sqrt(len(win)) * base) if hold > 0 else None
            poses, mounts = adjust_window_mounts(
                [w.H for w in win], np.array([[w.pitch_rad, w.height_m] for w in win]), times, links,
                self.cfg.ba_smoothness, free * base, pivot_px=self.pivot_px, rot_priors=priors, mean_weights=mean_w)
        else:
            poses = adjust_window([w.H for w in win], times, links, self.cfg.ba_smoothness, pivot_px=self.pivot_px,
                                  rot_priors=priors)
            mounts = np.zeros((len(win), 2))
        moved = max(float(np.abs(P[:2, 2] - w.H[:2, 2]).max()) for P, w in zip(poses, win))
        if self.gyro is not None:       # before the window's poses change, either way
            self.gyro.record(win[0].t_s, win[0].gyro_rad, win[0].H)
        if not np.isfinite(moved) or moved > MAX_MOVE_PX or not np.isfinite(mounts).all():
            return []
        for w, P, m in zip(win, poses, mounts):
            w.H, w.pitch_rad, w.height_m = P, float(m[0]), float(m[1])
        return win
