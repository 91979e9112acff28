"""The adjustment window (vision.chain_window): which frames it holds."""
import numpy as np
import pytest

from core.config import RoverConfig
from vision.chain_window import MAX_WINDOW_FRAMES, ChainWindow, WindowFrame


def _window(**stitch) -> ChainWindow:
    cfg = RoverConfig().vision.stitch
    for k, v in stitch.items():
        setattr(cfg, k, v)
    return ChainWindow(cfg, mount=None, mount_prior=None, gyro=None, pivot_px=(0.0, 0.0))


def _drive(win: ChainWindow, n: int, every: int) -> list[list[int]]:
    """n frames, a keyframe every ``every`` (marked after it is appended, as the stitcher does);
    the frame indices the window holds after each."""
    held = []
    for i in range(n):
        win.append(WindowFrame(i, 0.1 * i, np.eye(3), keyframe=i == 0))
        if i % every == 0 and i:
            win.mark_keyframe()
        held.append([w.index for w in win.frames])
    return held


def test_the_window_is_the_last_frames_by_default():
    held = _drive(_window(ba_window=10), 60, every=15)
    assert all(len(h) == min(i + 1, 10) and h[-1] == i for i, h in enumerate(held))


@pytest.mark.parametrize("every", [6, 15, 25])
def test_the_window_can_reach_back_to_hold_keyframe_links(every):
    """stitch.ba_window_keyframes 2: at 15 frames per keyframe (0.2 m/s at 10 fps) a 10-frame window
    never held a keyframe and the one before it; now it reaches back to the one before, never
    further than needed, and at 6 frames per keyframe it is the 10 frames as before."""
    held = _drive(_window(ba_window=10, ba_window_keyframes=2), 120, every=every)
    for i, h in enumerate(held):
        kfs = [k for k in h if k % every == 0]
        assert h[-1] == i and h == list(range(h[0], i + 1))
        assert len(h) >= min(i + 1, 10) and len(h) <= MAX_WINDOW_FRAMES
        if i >= 2 * every + 1:
            # the newest keyframe's link (to the keyframe before it) lies inside
            assert len(kfs) >= 2 or len(h) == 10, (i, h)
            # and nothing older than needed: the oldest frame is a keyframe, or the window is 10 frames
            assert h[0] % every == 0 or len(h) == 10 or i % every == 0, (i, h)
