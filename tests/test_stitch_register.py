"""Registration on real road texture: sub-pixel accuracy, guided search, rejections."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.register import Registrar, RegisterParams, apply_h, fit_rigid, refine_pairs, track

DATA = Path(__file__).parent / "data" / "stitch"


def _views(dx=50.0, dy=-3.0, rot_deg=0.4):
    tex = cv2.resize(cv2.imread(str(DATA / "003.jpg"), cv2.IMREAD_GRAYSCALE), (960, 640), interpolation=cv2.INTER_CUBIC)
    h, w = 400, 420
    prev = tex[100:100 + h, 100:100 + w].copy()
    # new view: prev px = R * new px + t, so new px = R^-1 (prev px - t)
    a = np.radians(rot_deg)
    T = np.array([[np.cos(a), -np.sin(a), dx], [np.sin(a), np.cos(a), dy], [0, 0, 1.0]])
    S = np.array([[1, 0, 100.0], [0, 1, 100.0], [0, 0, 1]])
    M = np.linalg.inv(S @ T)            # texture -> new view (after prev crop offset)
    new = cv2.warpAffine(tex, M[:2], (w, h), flags=cv2.INTER_LINEAR)
    return prev, new, T


def test_subpixel_registration_guided_by_prediction():
    prev, new, T = _views()
    reg = Registrar(RegisterParams(scale=0.5))
    fp, fn = reg.detect(prev), reg.detect(new)
    pred = np.array([[1, 0, 50.0 * 1.015], [0, 1, 0], [0, 0, 1]])   # odometry: 1.5 % scale error, no rotation
    r = reg.register(fn, fp, pred, (210, 200))
    assert r.ok, r.reason
    grid = np.stack(np.meshgrid(np.linspace(20, 400, 8), np.linspace(20, 380, 8)), -1).reshape(-1, 2)
    err_rigid = np.linalg.norm(apply_h(r.rigid, grid) - apply_h(T, grid), axis=1)
    err_h = np.linalg.norm(apply_h(r.H, grid) - apply_h(T, grid), axis=1)
    assert np.median(err_rigid) < 0.3 and np.median(err_h) < 0.5
    assert r.inliers >= 40


def test_prediction_far_off_finds_nothing_or_is_rejected():
    prev, new, _ = _views()
    reg = Registrar(RegisterParams(scale=0.5, search_radius_px=20, max_disagreement_px=10))
    wrong = np.array([[1, 0, 120.0], [0, 1, 0], [0, 0, 1]])
    r = reg.register(reg.detect(new), reg.detect(prev), wrong, (210, 200))
    assert not r.ok and r.reason


def test_blank_frame_rejected_with_reason():
    prev, _, _ = _views()
    reg = Registrar()
    r = reg.register(reg.detect(np.full_like(prev, 128)), reg.detect(prev), np.eye(3), (210, 200))
    assert not r.ok and "too few keypoints" in r.reason


def test_other_texture_is_not_accepted():
    prev, _, _ = _views()
    other = cv2.resize(cv2.imread(str(DATA / "017.jpg"), cv2.IMREAD_GRAYSCALE), (960, 640))[100:500, 100:520]
    reg = Registrar()
    r = reg.register(reg.detect(other), reg.detect(prev), np.array([[1, 0, 50.0], [0, 1, 0], [0, 0, 1]]), (210, 200))
    assert not r.ok


def test_fit_rigid_exact():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 300, (30, 2))
    a = 0.02
    M = np.array([[np.cos(a), -np.sin(a), 5.0], [np.sin(a), np.cos(a), -7.0], [0, 0, 1]])
    assert np.allclose(fit_rigid(src, apply_h(M, src)), M)


def test_simulated_frame_pairs_link_without_bias(tmp_path):
    # frames the simulator renders 0.3 m apart (a keyframe link) registered as the stitcher does,
    # against the true motion at the camera's ground point: with the renderer's coarse pyramid
    # levels sampled half a pixel off, every link came out +0.2 px along and across (a 0.7 mm/m
    # drift to the right and +0.07 % scale on every simulated run; issue 12)
    import math
    from drivers.sim.render import CameraPose, GroundRenderer
    from drivers.sim.road import VirtualRoad
    from core.config import load_config
    from vision.camera_model import CameraModel
    from vision.enhance import enhance
    from vision.stitch import Stitcher
    cfg = load_config(None, {"sim": {"road": {"length_m": 4.0, "width_m": 1.2, "seed": 11}}})
    cam = CameraModel.default(800, 600)
    ren = GroundRenderer(cam, VirtualRoad(cfg.sim.road), prefetch=False)
    st = Stitcher(cfg.vision.stitch, cam, tmp_path)

    def pose(x, y, h):
        return np.array([[math.cos(h), -math.sin(h), x], [math.sin(h), math.cos(h), y], [0, 0, 1.0]])

    def feats(x, y, h):
        img = ren.render(CameraPose(x, y, cam.height_m, h, cam.tilt_deg), motion_blur=False)
        return st.registrar.detect(cv2.cvtColor(st.rect.warp(enhance(img, st.enhance_params)), cv2.COLOR_BGR2GRAY))

    # a short drive, 0.15 m between frames, heading and offset wandering a little; links 0.3 m long
    poses = [(0.4 + 0.15 * k, 0.01 * (k % 3 - 1), 0.002 * (k % 4 - 1.5)) for k in range(9)]
    fs = [feats(*p) for p in poses]
    errs = []
    o = st.rect.origin_bev[:2]
    for k in range(len(poses) - 2):
        true = st.rect.ground_to_bev @ np.linalg.inv(pose(*poses[k])) @ pose(*poses[k + 2]) @ st.rect.bev_to_ground
        reg = st.registrar.register(fs[k + 2], fs[k], true, st.centre_px)
        assert reg.ok, reg.reason
        errs.append(apply_h(reg.rigid, o[None])[0] - apply_h(true, o[None])[0])
    st.close()
    along, across = np.mean(errs, axis=0)
    assert abs(along) < 0.08 and abs(across) < 0.1, (along, across)     # half-pixel levels: +0.22, +0.24


def test_refined_pairs_lie_on_the_true_motion():
    """Pairs matched ~0.5 px off (as keypoints of a reduced view are) come back to a few hundredths."""
    prev, new, T = _views(dx=30.2, dy=-1.7, rot_deg=0.3)
    rng = np.random.default_rng(3)
    src = np.stack([rng.uniform(60, 360, 200), rng.uniform(40, 360, 200)], 1)
    true = apply_h(T, src)
    noisy = true + rng.normal(0, 0.5, true.shape)
    s, d = refine_pairs(new, prev, src, noisy, window_px=25)
    assert len(s) >= 150                               # textured patches converge both ways
    before = np.median(np.linalg.norm(noisy - true, axis=1))
    after = np.median(np.linalg.norm(d - apply_h(T, s), axis=1))
    assert before > 0.4 and after < 0.1


def test_refinement_drops_pairs_that_do_not_align():
    """A pair matched to the wrong place (beyond the allowed shift) or on a blank patch is not kept."""
    prev, new, T = _views()
    src = np.array([[200.0, 200.0], [150.0, 250.0]])
    dst = apply_h(T, src) + np.array([[6.0, 0.0], [0.0, 0.0]])     # the first 6 px off
    blank = np.full_like(prev, 128)
    s, d = refine_pairs(new, prev, src, dst, window_px=25)
    assert len(s) == 1 and np.allclose(s[0], src[1])
    s, d = refine_pairs(new, blank, src, dst, window_px=25)
    assert len(s) == 0
    s, d = refine_pairs(new, prev, np.zeros((0, 2)), np.zeros((0, 2)))
    assert s.shape == (0, 2)


def test_tracked_corners_follow_the_motion_across_the_overlap():
    """Corners of the new view, placed by a motion 0.6 px and 0.5 mrad off, are tracked onto the true one."""
    prev, new, T = _views(dx=120.4, dy=2.3, rot_deg=0.2)
    off = np.array([[np.cos(5e-4), -np.sin(5e-4), 0.6], [np.sin(5e-4), np.cos(5e-4), -0.4], [0, 0, 1.0]]) @ T
    s, d = track(new, prev, off, window_px=25)
    assert len(s) >= 300
    assert np.all(apply_h(T, s)[:, 0] < prev.shape[1])            # only where the old view overlaps
    err = np.linalg.norm(d - apply_h(T, s), axis=1)
    assert np.median(err) < 0.1
    rot = fit_rigid(s, d)
    assert abs(np.arctan2(rot[1, 0], rot[0, 0]) - np.radians(0.2)) < 1e-4
    s, d = track(np.full_like(new, 90), prev, T)                   # a blank frame has no corners
    assert len(s) == 0
