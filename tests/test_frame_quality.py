"""vision.frame_quality on a real photograph (tests/data/stitch/003.jpg)."""
from pathlib import Path

import cv2
import numpy as np

from vision.frame_quality import MIN_HISTORY, FrameQuality, quality_problem

PHOTO = Path(__file__).parent / "data" / "stitch" / "003.jpg"


def _gray():
    return cv2.resize(cv2.imread(str(PHOTO), cv2.IMREAD_GRAYSCALE), (529, 400), interpolation=cv2.INTER_CUBIC)


def test_blank_and_clipped_frames_are_named():
    g = _gray()
    assert quality_problem(g) == ""
    assert quality_problem(np.full_like(g, 120)) == "blank frame (no texture)"
    clipped = g.copy()
    clipped[:, : int(0.7 * g.shape[1])] = 255
    assert quality_problem(clipped) == "over- or under-exposed frame"


def test_blur_along_travel_is_motion_blur_but_a_smooth_surface_is_not():
    g = _gray()
    q = FrameQuality()
    streak = cv2.blur(g, (25, 1))                 # smeared along the BEV columns (travel)
    assert q.check(streak) == ""                  # no history yet: nothing to compare with
    q = FrameQuality()
    for _ in range(MIN_HISTORY):
        assert q.check(g) == ""
    assert q.check(streak).startswith("motion blur")
    assert q.check(cv2.GaussianBlur(g, (0, 0), 4.0)) == ""     # dull everywhere: a smooth surface
    assert q.check(np.full_like(g, 120)) == "blank frame (no texture)"
