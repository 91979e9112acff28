"""Registration on real road texture: sub-pixel accuracy, guided search, rejections."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.register import Registrar, RegisterParams, apply_h, fit_rigid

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
