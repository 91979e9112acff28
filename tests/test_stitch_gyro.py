"""Gyro fusion in the stitcher (issue 12): the gyro's rotation between the frames of each link is a
prior on that link's rotation in the windowed adjustment, with the gyro's bias (which makes its
absolute heading drift) estimated against the chain."""
import functools
import math

import numpy as np
import pytest

from vision.gyro_fusion import GYRO_MIN_HISTORY_S, gyro_bias


def test_gyro_bias_is_the_rate_of_gyro_minus_chain():
    t = np.arange(0, 60, 0.6)
    rng = np.random.default_rng(0)
    chain = 0.002 * np.sin(t / 7)                                # the road's heading, as the chain sees it
    gyro = chain + 1.5e-4 * t + 0.3 + rng.normal(0, 1e-3, len(t))   # offset, bias, white noise
    b = gyro_bias(list(zip(t, gyro, chain)))
    assert b == pytest.approx(1.5e-4, abs=2e-5)
    # too short a history to tell a bias from the noise: no estimate, so no prior
    short = [(s, g, c) for s, g, c in zip(t, gyro, chain) if s < GYRO_MIN_HISTORY_S - 1]
    assert gyro_bias(short) is None


@functools.lru_cache(maxsize=1)
def _straight_drive(n: int = 56):
    """A straight simulated drive (0.15 m and 0.5 s between frames, heading wandering a little), with
    a gyro whose heading is the truth plus a bias of 2e-4 rad/s and a 3 mrad wiggle of 6 s period that
    the images do not show. Rendered once: both stitches of the test below read the same frames."""
    from drivers.sim.render import CameraPose, GroundRenderer
    from drivers.sim.road import VirtualRoad
    from core.config import load_config
    from vision.camera_model import CameraModel
    cfg = load_config(None, {"sim": {"road": {"length_m": 0.15 * n + 3.0, "width_m": 1.2, "seed": 11}}})
    cam = CameraModel.default(800, 600)
    ren = GroundRenderer(cam, VirtualRoad(cfg.sim.road), prefetch=False)
    t = 0.5 * np.arange(n)
    head = 0.002 * np.sin(t / 9.0)
    wiggle = 3e-3 * np.sin(2 * math.pi * t / 6.0)
    gyro = head + 2e-4 * t + wiggle
    x = 0.4 + 0.15 * np.arange(n)
    y = np.concatenate([[0.0], np.cumsum(0.15 * np.sin(head[:-1]))])
    images = [ren.render(CameraPose(float(x[k]), float(y[k]), cam.height_m, float(head[k]), cam.tilt_deg),
                         motion_blur=False) for k in range(n)]
    return cfg, cam, t, head, wiggle, gyro, x, images


def _drive(tmp_path, gyro_sigma_rad):
    """The drive above fed to the stitcher. Returns t_s, the chain's heading error per frame (its
    pose after the last adjustment that moved it) and the wiggle."""
    from vision.stitch import Stitcher
    cfg, cam, t, head, wiggle, gyro, x, images = _straight_drive()
    final = {}
    with Stitcher(cfg.vision.stitch, cam, tmp_path, gyro_sigma_rad=gyro_sigma_rad) as st:
        for k, img in enumerate(images):
            pl = st.add(k, int(1e9 * (10.0 + t[k])), img, float(x[k] - x[0]), float(gyro[k]))
            assert pl.rung in ("first", "keyframe", "previous", "dense"), pl.reason
            for w in st.chain.frames:            # the adjusted poses (placements.csv has them as placed)
                final[w.index] = math.atan2(w.H[1, 0], w.H[0, 0])
    ang = np.array([final[k] for k in range(len(images))])
    # BEV y grows to the right: a heading increase is a negative rotation of the BEV in the strip
    return t, (ang[0] - ang) - (head - head[0]), wiggle


def test_the_gyros_rotation_is_fused_with_its_bias_removed(tmp_path):
    """A gyro trusted far above the images (sigma 1e-5 rad): once its bias is known (10 s of adjusted
    frames) the chain's heading follows the gyro's wiggle, not its bias (+2e-4 rad/s). Without the
    fusion the chain does not see the wiggle."""
    for sigma, follows in ((1e-5, True), (None, False)):
        d = tmp_path / str(sigma)
        d.mkdir()
        t, err, wiggle = _drive(d, sigma)
        late = t > 16.0
        e = err[late] - err[late].mean()
        c = float(np.corrcoef(e, wiggle[late])[0, 1])
        gain = float(np.dot(e, wiggle[late]) / np.dot(wiggle[late], wiggle[late]))
        slope = float(np.polyfit(t[late], err[late], 1)[0])
        if follows:
            assert c > 0.9 and 0.7 < gain < 1.2, (c, gain, np.round(1e3 * err, 2))
            assert abs(slope) < 1e-4, (slope, np.round(1e3 * err, 2))       # the bias (2e-4) is not followed
        else:
            assert abs(gain) < 0.1, (c, gain, np.round(1e3 * err, 2))
