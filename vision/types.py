"""Data passed between vision steps and to the on-board detector."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class StripStretch:
    """A finished piece of the strip map (it will not be painted over again).

    The stitcher hands these to the on-board detector as the vehicle drives.
    """
    index: int                    # running number of the stretch in this run
    u0: int                       # strip pixel column of image[:, 0]
    v0: int                       # strip pixel row of image[0, :]
    image: np.ndarray             # H x W x 3 BGR uint8
    valid: np.ndarray             # H x W bool: pixels the strip actually covers
    mm_per_px: float
    pixel_to_run: Callable[[np.ndarray], np.ndarray]   # (N,2) strip (u, v) px -> (N,2) run frame (x_m, y_m)
    t_ns: int                     # timestamp of the newest frame that contributed
