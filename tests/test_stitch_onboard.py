"""OnboardVision as the daemon drives it: frames + odometry + pose in, strip and stretches out."""
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.base import Frame, Odometry, Pose
from core.bundle import BundleReader
from core.config import RoverConfig
from core.errors import VisionError
from vision.cli import odometry_at
from vision.onboard import OnboardVision
from vision.strip_store import StripStore
from vision.camera_model import CameraModel


@pytest.fixture(scope="module")
def sim_bundle(tmp_path_factory):
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = 5.0
    return Path(render_bundle(cfg, tmp_path_factory.mktemp("sim"), 1.2, 0.5))


def _cfg(**stitch):
    cfg = RoverConfig()
    cfg.vision.detect.enabled = False
    for k, v in stitch.items():
        setattr(cfg.vision.stitch, k, v)
    return cfg


def _feed(vision, bundle, blank_at=None):
    rd = BundleReader(bundle)
    frames = rd.frames()
    odo = odometry_at(rd.speed(), np.array([f.t_ns for f in frames]))
    for k, rec in enumerate(frames):
        img = rd.read_image(rec)
        if k == blank_at:
            img = np.zeros_like(img)
        # odometry as the daemon has it: polled a little before the exposure
        vision.process(Frame(rec.index, rec.t_ns, img, 2000, 2.0),
                       Odometry(rec.t_ns - 20_000_000, 0.5, float(odo[k]) - 0.5 * 0.02),
                       Pose(rec.t_ns, 0.0, 0.0, 0.0, 30.0))
    return CameraModel.load(rd.camera_yaml), len(frames)


def test_strip_built_and_stretches_handed_over(sim_bundle, tmp_path):
    events, stretches = [], []
    cam = CameraModel.load(BundleReader(sim_bundle).camera_yaml)
    with OnboardVision(_cfg(stretch_px=256, flush_every=5), tmp_path, cam, events.append, lambda m: None,
                       on_stretch=stretches.append) as vis:
        _, n = _feed(vis, sim_bundle, blank_at=8)
        assert (tmp_path / "strip" / "strip.json").exists()      # flushed during the run
    store = StripStore.open(tmp_path)
    u0, v0, u1, v1 = store.extent
    assert len(stretches) >= 3
    # stretches tile the strip in order without overlap, and match what is on disk
    assert stretches[0].u0 == u0 and stretches[-1].u0 + stretches[-1].image.shape[1] == u1
    for a, b in zip(stretches, stretches[1:]):
        assert b.u0 == a.u0 + a.image.shape[1] and b.index == a.index + 1
    s = stretches[1]
    disk, valid = store.read_region(s.u0, s.v0, s.u0 + s.image.shape[1], s.v0 + s.image.shape[0])
    assert (valid == s.valid).all() and (disk[valid] == s.image[s.valid]).all()
    assert s.mm_per_px == 1.0 and s.pixel_to_run(np.array([[1000.0, 0.0]]))[0, 0] == pytest.approx(1.0, abs=0.02)
    seams = [e for e in events if e["event"] == "seam"]
    assert len(seams) == 1 and "blank" in seams[0]["reason"]
    assert any(e["event"] == "note" and e.get("placed") == n for e in events)


def test_detector_enabled_but_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "vision.detect_worker", None)
    cfg = RoverConfig()
    cfg.vision.detect.enabled = True
    from vision.camera_model import CameraModel
    with pytest.raises(VisionError, match="detect_worker"):
        OnboardVision(cfg, tmp_path, CameraModel.default(), lambda e: None, lambda m: None)


def test_process_after_close_refused(tmp_path):
    from vision.camera_model import CameraModel
    vis = OnboardVision(_cfg(), tmp_path, CameraModel.default(), lambda e: None, lambda m: None)
    vis.close()
    vis.close()
    with pytest.raises(VisionError):
        vis.process(Frame(0, 1, np.zeros((600, 800, 3), np.uint8), 1, 1), Odometry(1, 0, 0), Pose(1, 0, 0, 0, 30))


def test_debug_hooks_see_each_stage(sim_bundle, tmp_path):
    from vision.stitch import Stitcher
    rd = BundleReader(sim_bundle)
    seen = []
    with Stitcher(_cfg().vision.stitch, CameraModel.load(rd.camera_yaml), tmp_path,
                  debug=lambda stage, idx, img: seen.append((stage, idx, img.shape))) as st:
        rec = rd.frames()[0]
        st.add(rec.index, rec.t_ns, rd.read_image(rec), 0.0)
    assert [s for s, _, _ in seen] == ["enhanced", "bev"]
    assert seen[0][2] == (600, 800, 3) and seen[1][2] == (st.rect.height, st.rect.width, 3)
