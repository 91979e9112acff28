"""The registration ladder (issue 12): lighting-robust features, the dense weak-texture matcher,
rungs recorded in placements.csv, gaps bridged without jumps, a speed log that stops early."""
import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.config import RoverConfig
from vision.cli import stitch_bundle
from vision.lighting import LightingParams, feature_mask, normalise
from vision.register import apply_h
from vision.stitch import RUNGS
from vision.weak_texture import DenseParams, reduce, register_dense

DATA = Path(__file__).parent / "data" / "stitch"
DIST_M = 1.2


def _texture(h=400, w=420, contrast=1.0):
    tex = cv2.resize(cv2.imread(str(DATA / "003.jpg"), cv2.IMREAD_GRAYSCALE), (960, 640), interpolation=cv2.INTER_CUBIC)
    t = tex.astype(np.float32)
    return np.clip(t.mean() + (t - t.mean()) * contrast, 0, 255).astype(np.uint8)


def _pair(tex, dx=50.0, dy=-3.0, rot_deg=0.4, h=400, w=420):
    prev = tex[100:100 + h, 100:100 + w].copy()
    a = np.radians(rot_deg)
    T = np.array([[np.cos(a), -np.sin(a), dx], [np.sin(a), np.cos(a), dy], [0, 0, 1.0]])
    S = np.array([[1, 0, 100.0], [0, 1, 100.0], [0, 0, 1]])
    new = cv2.warpAffine(tex, np.linalg.inv(S @ T)[:2], (w, h), flags=cv2.INTER_LINEAR)
    return prev, new, T


# ---- lighting --------------------------------------------------------------------------
def test_normalise_cancels_a_shadow_and_masks_its_border_and_clipped_pixels():
    g = _texture()[:300, :300]
    light = np.ones_like(g, np.float32)
    light[:, 150:] = 0.45                                       # a hard shadow over the right half
    shaded = np.clip(g * light, 0, 255).astype(np.uint8)
    n0, n1 = normalise(g).astype(np.float32), normalise(shaded).astype(np.float32)
    # away from the border the normalised views agree although the light differs by 2.2x ...
    assert np.corrcoef(n0[:, 180:].ravel(), n1[:, 180:].ravel())[0, 1] > 0.97
    # ... and the shaded half keeps the contrast of the sunlit one (the raw image has 45 % of it)
    assert abs(float(n1[:, :120].std()) - float(n1[:, 180:].std())) < 0.15 * float(n1[:, :120].std())
    m = feature_mask(shaded, LightingParams(edge_sigma_px=4.0))
    assert (m[:, 146:154] == 0).all()                           # the shadow border is masked
    assert (m[:, :120] > 0).mean() > 0.95 and (m[:, 190:] > 0).mean() > 0.95   # the texture is not
    sat = shaded.copy()
    sat[20:40, 20:40] = 255
    assert (feature_mask(sat)[25:35, 25:35] == 0).all()


# ---- the dense matcher ---------------------------------------------------------------------
@pytest.mark.parametrize("contrast", [1.0, 0.15])
def test_dense_matcher_recovers_motion_on_weak_texture(contrast):
    prev, new, T = _pair(_texture(contrast=contrast))
    p = DenseParams()
    a, b = reduce(normalise(prev), p.scale), reduce(normalise(new), p.scale)
    pred = np.array([[1, 0, 50.0 * 1.04], [0, 1, 5.0], [0, 0, 1]])      # odometry 4 % long, 8 px off sideways
    r = register_dense(b, a, pred, (210, 200), p)
    assert r.ok, r.reason
    grid = np.stack(np.meshgrid(np.linspace(20, 400, 8), np.linspace(20, 380, 8)), -1).reshape(-1, 2)
    assert np.median(np.linalg.norm(apply_h(r.rigid, grid) - apply_h(T, grid), axis=1)) < 0.3
    assert len(r.src) >= 20 and np.allclose(apply_h(r.rigid, r.src), r.dst)


def test_dense_matcher_refuses_one_directional_texture_and_other_texture():
    p = DenseParams()
    stripes = np.tile((128 + 40 * np.sin(np.arange(420) / 3.0)).astype(np.uint8), (400, 1))   # constant along rows
    s = reduce(normalise(stripes), p.scale)
    r = register_dense(s, s, np.array([[1, 0, 0], [0, 1, 30.0], [0, 0, 1]]), (210, 200), p)
    assert not r.ok and "one direction" in r.reason
    prev, _, _ = _pair(_texture())
    other = cv2.resize(cv2.imread(str(DATA / "017.jpg"), cv2.IMREAD_GRAYSCALE), (960, 640))[100:500, 100:520]
    r = register_dense(reduce(normalise(other), p.scale), reduce(normalise(prev), p.scale),
                       np.array([[1, 0, 50.0], [0, 1, 0], [0, 0, 1]]), (210, 200), p)
    assert not r.ok


# ---- the pipeline ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_bundle(tmp_path_factory):
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = DIST_M + 4
    return Path(render_bundle(cfg, tmp_path_factory.mktemp("sim"), DIST_M, 0.5))


@pytest.fixture
def bundle(sim_bundle, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(sim_bundle, dst, ignore=shutil.ignore_patterns("strip", ".strip*"))
    return dst


def _placements(bundle):
    with (bundle / "strip" / "placements.csv").open() as fh:
        return list(csv.DictReader(fh))


def _errors(bundle):
    """Per trajectory row: estimated minus true camera ground point (m), in frame order."""
    with (bundle / "sim" / "frames.csv").open() as fh:
        truth = {int(r["t_ns"]): (float(r["x_m"]), float(r["y_m"])) for r in csv.DictReader(fh)}
    with (bundle / "strip" / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return np.array([(float(r["x_m"]) - truth[int(r["t_ns"])][0], float(r["y_m"]) - truth[int(r["t_ns"])][1])
                     for r in rows])


def _frame(bundle, k):
    with (bundle / "frames.csv").open() as fh:
        return bundle / list(csv.DictReader(fh))[k]["file"]


def test_every_placement_names_its_rung(bundle):
    counts = stitch_bundle(bundle)
    rows = _placements(bundle)
    assert rows[0]["rung"] == "first" and all(r["rung"] in RUNGS + ("first", "skipped") for r in rows)
    info = json.loads((bundle / "strip" / "strip.json").read_text())
    rungs = info.get("info", info)["rungs"] if "rungs" not in info else info["rungs"]
    assert sum(rungs.values()) == counts["frames"] and rungs["odometry"] == 0


def _fade(bundle, frames=range(10, 14)):
    for k in frames:
        p = _frame(bundle, k)
        im = cv2.imread(str(p)).astype(np.float32)
        m = cv2.blur(im, (41, 41))
        cv2.imwrite(str(p), np.clip(0.6 * (m + 0.25 * (im - m)), 0, 255).astype(np.uint8))


@pytest.mark.parametrize("lift", [True, False])
def test_faded_frames_placed_by_image_not_odometry(bundle, monkeypatch, lift):
    """Frames with a quarter of the contrast, darker (a fresh smooth surface, a wet patch, an
    exposure step down): with the contrast lift some keypoint rung places them; without it the
    raw keypoints fail and the lighting-normalised or dense rung must. Before the ladder they
    were placed by odometry and flagged."""
    import functools
    import vision.stitch
    from vision.register import RegisterParams
    if not lift:
        monkeypatch.setattr(vision.stitch, "RegisterParams", functools.partial(RegisterParams, lift_below_dn=0.0))
    _fade(bundle)
    counts = stitch_bundle(bundle)
    faded = _placements(bundle)[10:14]
    allowed = ("keyframe", "previous", "wide", "dense") if lift else ("wide", "dense", "previous")
    assert all(r["rung"] in allowed for r in faded), [(r["rung"], r["reason"]) for r in faded]
    assert lift or any(r["rung"] in ("wide", "dense") for r in faded)
    assert all(r["fallback"] == "0" for r in faded) and counts["fallback"] == 0
    assert np.hypot(*_errors(bundle).T).max() < 0.01


def test_gap_bridged_without_a_jump(bundle):
    """Four blank frames: placed by odometry (flagged), the next frame re-registers to the last good
    keyframe and the bundle adjustment spreads the correction: no step error of 5 mm or more
    across the gap (elsewhere the 0.3 deg pitch vibration alone gives steps of up to ~6 mm)."""
    for k in range(12, 16):
        p = _frame(bundle, k)
        cv2.imwrite(str(p), np.full_like(cv2.imread(str(p)), 128))
    stitch_bundle(bundle)
    rows = _placements(bundle)
    assert [r["rung"] for r in rows[12:16]] == ["odometry"] * 4
    assert rows[16]["rung"] == "keyframe" and rows[16]["fallback"] == "0"
    err = _errors(bundle)
    steps = np.hypot(*np.diff(err[10:19], axis=0).T)
    assert steps.max() < 0.005 and np.hypot(*err.T).max() < 0.01


def test_speed_log_that_stops_early_is_flagged_naming_the_file(bundle):
    lines = (bundle / "speed.csv").read_text().splitlines()
    (bundle / "speed.csv").write_text("\n".join(lines[: int(len(lines) * 0.6)]) + "\n")
    counts = stitch_bundle(bundle)
    rows = _placements(bundle)
    late = [r for r in rows if "speed.csv" in r["reason"]]
    assert late and "odometry extrapolated" in late[0]["reason"] and str(bundle / "speed.csv") in late[0]["reason"]
    assert counts["placed"] == counts["frames"] and counts["fallback"] == 0
    assert np.hypot(*_errors(bundle).T).max() < 0.01


def test_imu_heading_in_pose_csv_is_used_across_plus_minus_pi(bundle):
    """pose.csv from an IMU whose absolute heading sits at 180 deg (wrapping to -180 and back):
    the prediction must not turn round, every frame still registers on the image."""
    with (bundle / "sim" / "frames.csv").open() as fh:
        truth = list(csv.DictReader(fh))
    lines = ["t_ns,x_m,y_m,heading_rad,cam_tilt_deg"]
    for k, r in enumerate(truth):
        h = np.pi - 0.002 + 0.004 * (k % 2) + float(r["heading_rad"])
        h = (h + np.pi) % (2 * np.pi) - np.pi
        lines.append(f"{r['t_ns']},{r['x_m']},{r['y_m']},{h:.6f},30.0")
    (bundle / "pose.csv").write_text("\n".join(lines) + "\n")
    counts = stitch_bundle(bundle)
    assert counts["fallback"] == 0 and counts["placed"] == counts["frames"]
    rows = _placements(bundle)
    assert all(r["rung"] in ("first", "keyframe", "previous") for r in rows), [(r["rung"], r["reason"]) for r in rows]
