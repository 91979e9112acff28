"""Replay camera: a recorded (simulated) bundle played back as a live camera."""
from __future__ import annotations

import shutil
import time

import cv2
import numpy as np
import pytest

from drivers.camera_replay import ReplayCamera
from drivers.sim.offline import render_bundle
from core.bundle import BundleReader
from core.config import load_config
from core.errors import CameraError, CameraStallError
from vision.camera_model import CameraModel

SIM = {"camera": {"width": 160, "height": 120, "fps": 20.0},
       "sim": {"road": {"length_m": 4.0, "width_m": 1.2, "resolution_mm": 3.0}}}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return render_bundle(load_config(None, SIM), tmp_path_factory.mktemp("rec") / "run", distance_m=0.2)


def replay_cfg(bundle, realtime=True):
    return load_config(None, {"camera": {"backend": "replay", "replay_bundle": str(bundle),
                                         "replay_realtime": realtime}})


def test_plays_every_frame_rebased_and_paced(recorded):
    rd = BundleReader(recorded)
    recs = rd.frames()
    with ReplayCamera(replay_cfg(recorded)) as cam:
        assert cam.camera_model().to_dict() == CameraModel.load(rd.camera_yaml).to_dict()
        assert (cam.width, cam.height) == (160, 120)
        t_start = time.monotonic_ns()
        cam.start()
        got = []
        for _ in range(5):
            f = cam.capture(1.0)
            assert time.monotonic_ns() >= f.t_ns          # never handed out before its time
            got.append(f)
    assert [f.seq for f in got] == [r.index for r in recs[:5]]
    assert abs(got[0].t_ns - t_start) < 50_000_000        # re-based onto the clock at start
    assert list(np.diff([f.t_ns for f in got])) == list(np.diff([r.t_ns for r in recs[:5]]))
    assert np.array_equal(got[2].image, rd.read_image(recs[2]))
    assert got[0].exposure_us == 2000 and got[0].analogue_gain == 2.0


def test_end_of_recording_is_a_stall_after_the_timeout(recorded):
    n = len(BundleReader(recorded).frames())
    with ReplayCamera(replay_cfg(recorded, realtime=False)) as cam:
        cam.start()
        for _ in range(n):
            cam.capture(1.0)
        t = time.monotonic()
        with pytest.raises(CameraStallError, match="end of recording"):
            cam.capture(0.2)
        assert time.monotonic() - t >= 0.19


def test_missing_and_unreadable_frames_are_skipped_and_counted(recorded, tmp_path):
    b = tmp_path / "copy"
    shutil.copytree(recorded, b)
    (b / "frames" / "000002.jpg").unlink()
    (b / "frames" / "000004.jpg").write_bytes(b"\xff\xd8 torn jpeg")
    cv2.imwrite(str(b / "frames" / "000005.jpg"), np.zeros((10, 10, 3), np.uint8))   # wrong size
    with ReplayCamera(replay_cfg(b, realtime=False)) as cam:
        cam.start()
        seqs = [cam.capture(1.0).seq for _ in range(4)]
    assert seqs == [0, 1, 3, 6]
    assert cam.skipped == 3
    assert cam.skipped_files == ["frames/000002.jpg", "frames/000004.jpg", "frames/000005.jpg"]


def test_realtime_timeout_before_a_far_frame(recorded, tmp_path):
    b = tmp_path / "gap"
    shutil.copytree(recorded, b)
    lines = (b / "frames.csv").read_text().splitlines()
    head, rows = lines[0], lines[1:3]
    idx, t, rest = rows[1].split(",", 2)
    rows[1] = f"{idx},{int(t) + 3_000_000_000},{rest}"       # next frame 3 s later
    (b / "frames.csv").write_text("\n".join([head] + rows) + "\n")
    with ReplayCamera(replay_cfg(b, realtime=True)) as cam:
        cam.start()
        cam.capture(1.0)
        with pytest.raises(CameraStallError, match="no frame within"):
            cam.capture(0.2)


def test_bad_bundles_are_camera_errors(tmp_path, recorded):
    with pytest.raises(CameraError, match="not a bundle folder"):
        ReplayCamera(replay_cfg(tmp_path / "nowhere"))
    b = tmp_path / "empty"
    shutil.copytree(recorded, b)
    (b / "frames.csv").write_text("index,t_ns,file\n")
    with pytest.raises(CameraError, match="has no frames"):
        ReplayCamera(replay_cfg(b))
    (b / "camera.yaml").unlink()
    with pytest.raises(CameraError, match="camera.yaml"):
        ReplayCamera(replay_cfg(b))
    cam = ReplayCamera(replay_cfg(recorded))
    with pytest.raises(CameraError, match="before start"):
        cam.capture(0.1)
