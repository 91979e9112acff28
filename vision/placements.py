"""Where each frame went: :class:`Placement` and ``strip/placements.csv`` (docs/strip.md).

One row per frame as it is placed (before the adjustment moves it): its homography into the strip,
the registration's inliers, whether it was flagged (a fallback or a seam), whether it was painted,
the reason in words and the rung of the registration ladder (vision.ladder) that placed it.
Rows are flushed as written, so a killed process leaves every placed frame on disk.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PLACEMENT_COLUMNS = ["index", "t_ns"] + [f"h{r}{c}" for r in range(3) for c in range(3)] + \
                    ["inliers", "fallback", "painted", "reason", "rung"]


@dataclass
class Placement:
    index: int
    t_ns: int
    H: np.ndarray | None         # frame BEV px -> strip px (mount pitch and height corrected); None when skipped
    inliers: int = 0
    fallback: bool = False
    painted: bool = False
    reason: str = ""
    rung: str = ""               # which rung of the registration ladder placed it (vision.ladder.RUNGS)
    pose: np.ndarray | None = None   # rigid placement of the corrected BEV (the camera track); None = H
    pitch_rad: float = 0.0       # the frame's mount pitch and height off the calibration (vision.mount)
    height_m: float = 0.0


class PlacementLog:
    """``placements.csv``, written a row at a time."""

    def __init__(self, path: Path):
        self.path = path
        self._fh = path.open("w", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(PLACEMENT_COLUMNS)
        self._fh.flush()

    def write(self, pl: Placement) -> None:
        hs = [""] * 9 if pl.H is None else [f"{v:.9g}" for v in pl.H.ravel()]
        self._csv.writerow([pl.index, pl.t_ns, *hs, pl.inliers, int(pl.fallback), int(pl.painted), pl.reason, pl.rung])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "PlacementLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
