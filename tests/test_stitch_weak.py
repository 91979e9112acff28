"""Weak texture (issue 12): frames whose keypoint link is weak are linked densely to the keyframe,
which moves on only when that link's overlap runs out, instead of every frame becoming a keyframe
(0.05 m links of 1-2 mrad each, integrated into the heading)."""
import csv
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.conditions import Conditions
from core.config import RoverConfig
from vision.cli import stitch_bundle

from stitch_support import counted_tracking, drive

DIST_M = 2.5


@pytest.fixture(scope="module")
def smooth_bundle(tmp_path_factory):
    """A run over a fresh, smooth surface (20 % of the texture's contrast) from start to end."""
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = DIST_M + 4
    cond = Conditions("smooth", low_texture=((-5.0, DIST_M + 5.0),))
    b = Path(render_bundle(cfg, tmp_path_factory.mktemp("smooth"), DIST_M, conditions=cond))
    stitch_bundle(b)
    return b


def _rows(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_weak_frames_link_densely_to_a_keyframe_that_moves_on_by_overlap(smooth_bundle):
    rows = _rows(smooth_bundle / "strip" / "placements.csv")[1:]
    dense = [r for r in rows if "dense link to keyframe" in r["reason"]]
    assert len(dense) >= 0.6 * len(rows), [(r["rung"], r["inliers"], r["reason"]) for r in rows[:10]]
    assert all(r["rung"] == "dense" for r in dense)
    refs = sorted({int(re.search(r"dense link to keyframe (\d+)", r["reason"]).group(1)) for r in dense})
    # keyframes 3-4 frames (0.15-0.2 m) apart, not every frame (the old code: one per frame)
    assert len(refs) <= len(rows) / 2.5, refs
    assert np.median(np.diff(refs)) >= 3


def test_weak_texture_heading_stays_within_a_milliradian(smooth_bundle):
    """Heading of every placed frame against the simulator's truth (the chain's rotation noise)."""
    truth = {int(r["t_ns"]): float(r["heading_rad"]) for r in _rows(smooth_bundle / "sim" / "frames.csv")}
    rows = _rows(smooth_bundle / "strip" / "placements.csv")
    ang = np.array([math.atan2(float(r["h10"]), float(r["h00"])) for r in rows])
    head = np.array([truth[int(r["t_ns"])] for r in rows])
    # BEV y grows to the right: a heading increase is a negative rotation of the BEV in the strip
    err = (ang - ang[0]) + (head - head[0])
    # the keyframe chain's heading, not a single leaf frame's link (one of 62 keypoints had 2.6 mrad);
    # every frame a keyframe: median 5.2 mrad, the last ten 7.2 mrad; dense links: 0.56 and 0.5
    assert np.median(np.abs(err)) < 1.5e-3, np.round(1e3 * err, 2)
    assert abs(float(np.mean(err[-10:]))) < 2e-3, np.round(1e3 * err, 2)


@pytest.mark.parametrize("min_pairs", [0, 100000])
def test_a_dense_keyframe_link_can_be_tracked(smooth_bundle, tmp_path, min_pairs):
    """stitch.dense_keyframe_track: when a dense-linked frame becomes the keyframe, its link to the old
    keyframe is tracked from the dense match (real pairs over the overlap, whose mount the link fit
    solves)."""
    from vision.stitch import TRACK_LINK_POINTS
    truth = {int(r["t_ns"]): float(r["heading_rad"]) for r in _rows(smooth_bundle / "sim" / "frames.csv")}
    dense_kf, tracked_links, err, n_calls = 0, 0, [], 0
    with counted_tracking() as calls:
        for k, st, pl, before, new_kf in drive(smooth_bundle, tmp_path / "out", dense_keyframe_track=True,
                                               dense_keyframe_track_min_pairs=min_pairs):
            if new_kf and pl.rung == "dense":
                dense_kf += 1
                link = st.chain.frames[-1].links[0]
                # the keyframe link's tracking call is this frame's first (its cross links' follow)
                if len(calls) > n_calls and calls[n_calls] >= max(st.cfg.min_inliers, min_pairs):
                    tracked_links += 1
                    # the link carries the tracked pairs, not the dense matcher's grid
                    assert len(link[1]) == min(calls[n_calls], TRACK_LINK_POINTS)
                elif len(calls) > n_calls:
                    assert len(link[1]) <= 40            # under the floor: the dense link stays
            n_calls = len(calls)
            if pl.H is not None:
                err.append(math.atan2(pl.H[1, 0], pl.H[0, 0]) + truth[pl.t_ns])
    if min_pairs:
        assert dense_kf >= 3 and tracked_links == 0
        return
    assert dense_kf >= 3 and tracked_links >= dense_kf - 1
    # on this very smooth surface the few tracked corners (about 20 a link) hold the heading less well
    # than the dense link (median 2.3 against under 1.5 mrad): why the option is off by default
    err = np.array(err) - err[0]
    assert np.median(np.abs(err)) < 3e-3, np.round(1e3 * err, 2)


def _along_track_steps_mm(bundle):
    """Frame-to-frame change of the camera track's along-track error (mm): a frame placed with the
    wrong mount pitch is shifted along the road and back."""
    truth = {int(r["t_ns"]): float(r["x_m"]) for r in _rows(bundle / "sim" / "frames.csv")}
    traj = np.loadtxt(bundle / "strip" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    return 1e3 * np.diff(traj[:, 2] - np.array([truth[int(t)] for t in traj[:, 1]]))


def test_dense_frames_can_take_their_mount_from_their_keypoints(smooth_bundle, tmp_path):
    """stitch.dense_link_keypoint_mount: the dense link aligns the calibrated views rigidly, so a dense
    frame's vibration pitch stays in its along-track position; its keypoints (too few for the rotation)
    still show the keystone. Measured on this run: along-track step rms 1.91 -> 1.40 mm."""
    assert not RoverConfig().vision.stitch.dense_link_keypoint_mount       # off: bench/RESULTS.md, session 17
    copy = tmp_path / "b"
    shutil.copytree(smooth_bundle, copy, ignore=shutil.ignore_patterns("strip", "hfr"))
    cfg = RoverConfig()
    cfg.vision.stitch.dense_link_keypoint_mount = True
    stitch_bundle(copy, cfg)
    rows = _rows(copy / "strip" / "placements.csv")
    assert sum(r["rung"] == "dense" for r in rows) >= 0.6 * len(rows)
    base, keyp = _along_track_steps_mm(smooth_bundle), _along_track_steps_mm(copy)
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))
    assert rms(keyp) < 0.85 * rms(base), (rms(keyp), rms(base))
    assert np.percentile(np.abs(keyp), 90) < np.percentile(np.abs(base), 90)
    # the dense frames' mount is solved, not left at the calibration
    obs = [pl.pitch_rad for k, st, pl, *_ in drive(smooth_bundle, tmp_path / "out", dense_link_keypoint_mount=True)
           if pl.rung == "dense"]
    assert np.mean(np.abs(obs) > 1e-5) > 0.8
