"""Tie the strip to the world without GPS (step 7).

Two scale estimates, neither truth: the calibrated bird's-eye view is metric up to its
calibration and the camera's height/pitch vibration (sigma ``bev_sigma``); the method's
scale-drift correction, physical path length from odometry over path length in the strip,
carries the odometry's 1-2 % scale error (sigma ``odometry_sigma``). They are fused by
inverse-variance weighting of their logarithms; the result becomes the strip <-> run-frame
mapping (:class:`vision.strip_store.RunMapping`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.strip_store import RunMapping


@dataclass
class ScaleEstimate:
    scale: float                 # run metres per nominal strip metre
    strip_path_m: float          # path length measured in the strip (nominal metres)
    odometry_path_m: float       # path length reported by odometry
    odometry_weight: float       # share of the odometry ratio in the fused log-scale

    def to_dict(self) -> dict:
        return {"scale": self.scale, "strip_path_m": self.strip_path_m,
                "odometry_path_m": self.odometry_path_m, "odometry_weight": self.odometry_weight}


def path_length(points_m: np.ndarray) -> float:
    if len(points_m) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points_m, axis=0), axis=1).sum())


def fuse_scale(strip_path_m: float, odometry_path_m: float, odometry_sigma: float,
               bev_sigma: float, min_path_m: float = 0.5) -> ScaleEstimate:
    """Fused scale from the two path lengths (1.0 until the run is long enough to tell)."""
    if strip_path_m < min_path_m or odometry_path_m <= 0:
        return ScaleEstimate(1.0, strip_path_m, odometry_path_m, 0.0)
    w_odo = (1 / odometry_sigma ** 2) / (1 / odometry_sigma ** 2 + 1 / bev_sigma ** 2)
    log_ratio = math.log(odometry_path_m / strip_path_m)
    return ScaleEstimate(math.exp(w_odo * log_ratio), strip_path_m, odometry_path_m, w_odo)


def mapping_for(mm_per_px: float, estimate: ScaleEstimate, u_end_px: float) -> RunMapping:
    return RunMapping.uniform(mm_per_px, estimate.scale, u_end_px)
