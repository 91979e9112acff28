"""Windowed bundle adjustment and the scale fusion, on synthetic chains with known answers."""
import math

import numpy as np
import pytest

from vision.bundle_adjust import Link, adjust_window, pose_to_matrix
from vision.georef import fuse_scale, path_length


def _chain(n, rng, noise_px):
    true = [pose_to_matrix(np.array([0.0005 * k, 50.0 * k, 0.2 * k])) for k in range(n)]
    pts = rng.uniform(0, 500, (60, 2))
    links = []
    for i in range(1, n):
        for j in (i - 1, i - 2):
            if j < 0:
                continue
            w = np.c_[pts, np.ones(len(pts))] @ true[i].T
            b = (np.linalg.inv(true[j]) @ w.T).T[:, :2]
            links.append(Link(i, j, pts + rng.normal(0, noise_px, pts.shape), b + rng.normal(0, noise_px, pts.shape)))
    return true, links


def test_adjustment_pulls_a_perturbed_window_onto_the_truth():
    rng = np.random.default_rng(0)
    true, links = _chain(8, rng, 0.2)
    start = [true[0]] + [pose_to_matrix(np.array([0.0005 * k + 0.003, 50.0 * k + 4, 0.2 * k - 3])) for k in range(1, 8)]
    out = adjust_window(start, np.arange(8) * 0.1, links, smoothness=0.05)
    assert np.allclose(out[0], true[0])                       # the oldest pose stays fixed
    err = max(np.abs(o[:2, 2] - t[:2, 2]).max() for o, t in zip(out, true))
    assert err < 0.3
    before = max(np.abs(s[:2, 2] - t[:2, 2]).max() for s, t in zip(start, true))
    assert before > 3


def test_smoothness_damps_one_bad_pose_without_links():
    rng = np.random.default_rng(1)
    true, links = _chain(6, rng, 0.0)
    links = [lk for lk in links if 3 not in (lk.i, lk.j)]    # frame 3 has no measurement at all
    start = [t.copy() for t in true]
    start[3] = pose_to_matrix(np.array([0.0015, 150.0 + 12, 0.6 - 5]))
    out = adjust_window(start, np.arange(6) * 0.1, links, smoothness=1.0)
    assert abs(out[3][0, 2] - true[3][0, 2]) < 1.0 and abs(out[3][1, 2] - true[3][1, 2]) < 1.0


def test_scale_fusion_weights_by_uncertainty():
    # odometry says 1.5 % longer than the strip; odometry sigma 1.5 %, bird's-eye sigma 0.3 %
    est = fuse_scale(30.0, 30.45, 0.015, 0.003)
    w = (1 / 0.015 ** 2) / (1 / 0.015 ** 2 + 1 / 0.003 ** 2)
    assert est.odometry_weight == pytest.approx(w)
    assert est.scale == pytest.approx(math.exp(w * math.log(30.45 / 30.0)))
    assert 1.0 < est.scale < 1.001
    # equal trust: halfway (in log scale)
    assert fuse_scale(10.0, 10.2, 0.01, 0.01).scale == pytest.approx(math.sqrt(1.02))
    # too short to tell
    assert fuse_scale(0.2, 0.3, 0.015, 0.003).scale == 1.0
    assert path_length(np.array([[0, 0], [3, 4], [3, 5]])) == pytest.approx(6.0)


def test_an_along_track_step_does_not_turn_the_keyframe():
    # the stitcher's window: frames 1-6 registered to keyframe 0, 7-9 to the new keyframe 6; the
    # frames between the keyframes measured 2 px too far along (what pitch vibration does to the
    # short links). Smoothing the velocity of BEV (0, 0), a corner 400 px beside the footprint's
    # centre line, turned that step into +0.021 mrad at every keyframe: a heading drift of the
    # whole chain (200 m simulated: 1.1 m lateral without the adjustment, 3.1 m with it; issue 12)
    rng = np.random.default_rng(3)
    true = [pose_to_matrix(np.array([0.0, 50.0 * k, 0.0])) for k in range(10)]
    links = []
    for i, j in [(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0), (7, 6), (8, 6), (9, 6)]:
        d = 50.0 * (i - j)
        a = np.c_[rng.uniform(0, 529 - d, 60), rng.uniform(0, 801, 60)]
        links.append(Link(i, j, a, a + [d + (2.0 if j == 0 and i < 6 else 0.0), 0.0]))
    out = adjust_window([t.copy() for t in true], np.arange(10) * 0.1, links, 0.05, pivot_px=(264.5, 400.5))
    turn = [math.atan2(o[1, 0], o[0, 0]) for o in out]
    assert max(abs(t) for t in turn[6:]) < 5e-6, turn          # pivot (0, 0): 2.1e-5


def test_a_gyro_rotation_prior_pulls_a_biased_link_towards_the_gyro():
    # two keyframes 0 and 3, frames between registered to keyframe 0; the keyframe link's points
    # carry a rotation error of 1 mrad; the gyro says the true rotation. With the gyro weight equal
    # to the link's own rotation information, the error about halves; without the prior it stays
    rng = np.random.default_rng(5)
    true = [pose_to_matrix(np.array([0.0, 50.0 * k, 0.0])) for k in range(4)]
    err = pose_to_matrix(np.array([1e-3, 0.0, 0.0]))
    links = []
    for i in (1, 2, 3):
        d = 50.0 * i
        a = np.c_[rng.uniform(0, 529 - d, 60), rng.uniform(0, 801, 60)]
        T = np.linalg.inv(true[0]) @ true[i] @ (err if i == 3 else np.eye(3))
        b = (np.c_[a, np.ones(len(a))] @ T.T)[:, :2]
        links.append(Link(i, 0, a, b))
    start = [t.copy() for t in true]
    start[3] = true[3] @ err
    plain = adjust_window([s.copy() for s in start], np.arange(4) * 0.1, links, 0.0)
    assert math.atan2(plain[3][1, 0], plain[3][0, 0]) == pytest.approx(1e-3, abs=2e-5)
    # the link's rotation information: sum of squared lever arms about the points' centre
    a = links[2].src
    lever = math.sqrt(((a - a.mean(0)) ** 2).sum())
    out = adjust_window([s.copy() for s in start], np.arange(4) * 0.1, links, 0.0,
                        rot_priors=[(3, 0, 0.0, lever)])
    turn = math.atan2(out[3][1, 0], out[3][0, 0])
    assert turn == pytest.approx(0.5e-3, abs=0.1e-3), turn
