"""Vehicle pose from odometry and (optionally) an IMU heading: dead reckoning in the run frame.

The origin is the first odometry sample given to ``update``; each distance
increment is laid along the heading (mean of the previous and the current one,
the midpoint rule, so a steady turn does not bias the position to one side).
Heading comes from the IMU when one is configured, else from
``PoseConfig.fixed_heading_rad``, and is reported as is (absolute); with the
default fixed heading 0 the axes are those of the run frame (x forward along the
initial direction of travel, y to the left). The estimate
inherits the odometry's scale error: later stages correct it against the strip.
"""
from __future__ import annotations

import math
from typing import Protocol

from drivers.base import Odometry, Pose
from core.config import PoseConfig
from core.errors import ConfigError, ProtocolError


class HeadingSource(Protocol):
    """An IMU (or anything) that tells the vehicle heading at a monotonic_ns time."""

    def heading_rad(self, t_ns: int) -> float: ...


def wrap_angle(a_rad: float) -> float:
    """Into [-pi, pi)."""
    return (a_rad + math.pi) % (2 * math.pi) - math.pi


class PoseEstimator:
    def __init__(self, cfg: PoseConfig, cam_tilt_deg: float, imu: HeadingSource | None = None):
        if cfg.imu != "none" and imu is None:
            raise ConfigError(f"key 'pose.imu': {cfg.imu!r} but no IMU was given to the pose estimator")
        self.cfg = cfg
        self.cam_tilt_deg = float(cam_tilt_deg)
        self.imu = imu
        self._last_distance_m: float | None = None
        self._heading_rad = 0.0
        self.x_m = 0.0
        self.y_m = 0.0
        self.samples = 0

    def _heading(self, t_ns: int) -> float:
        if self.imu is None:
            return float(self.cfg.fixed_heading_rad)
        h = float(self.imu.heading_rad(t_ns))
        if not math.isfinite(h):
            raise ProtocolError(f"IMU heading {h!r} at t_ns={t_ns} is not a finite number")
        return h

    def update(self, odometry: Odometry) -> Pose:
        """Advance by the odometry distance since the previous call; the first call sets the origin."""
        d = odometry.distance_m
        if not math.isfinite(d):
            raise ProtocolError(f"odometry distance {d!r} at t_ns={odometry.t_ns} is not a finite number")
        heading = self._heading(odometry.t_ns)
        if self._last_distance_m is None:
            self._heading_rad = heading
            self._last_distance_m = d
        step_m = d - self._last_distance_m     # negative when reversing
        mid = self._heading_rad + 0.5 * wrap_angle(heading - self._heading_rad)
        self.x_m += step_m * math.cos(mid)
        self.y_m += step_m * math.sin(mid)
        self._last_distance_m = d
        self._heading_rad = heading
        self.samples += 1
        return self.pose(odometry.t_ns)

    def pose(self, t_ns: int) -> Pose:
        """The latest estimate, stamped ``t_ns``."""
        return Pose(t_ns=t_ns, x_m=self.x_m, y_m=self.y_m, heading_rad=wrap_angle(self._heading_rad),
                    cam_tilt_deg=self.cam_tilt_deg)
