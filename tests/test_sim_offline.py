"""Offline rendering of a drive into a closed bundle with ground truth; the truth reader."""
from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.sim.offline import main, render_bundle
from drivers.sim.truth import FRAME_COLS, load_truth
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from core.config import load_config
from core.errors import BundleError, ConfigError
from vision.camera_model import CameraModel

OVER = {"camera": {"width": 256, "height": 192, "fps": 10.0},
        "sim": {"road": {"length_m": 6.0, "width_m": 1.6, "resolution_mm": 2.0, "seed": 11},
                "motor": {"odometry_scale_bias": 0.02, "odometry_noise_mps": 0.004}}}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    out = tmp_path_factory.mktemp("offline") / "run"
    return render_bundle(load_config(None, OVER), out, distance_m=1.5, speed_mps=0.5)


def test_bundle_is_readable_by_the_bundle_reader(bundle):
    rd = BundleReader(bundle)
    frames = rd.frames()
    assert 30 <= len(frames) <= 45                      # 1.5 m at 0.5 m/s after a 1 s ramp, 10 fps
    assert [f.index for f in frames] == list(range(len(frames)))
    assert set(np.diff([f.t_ns for f in frames])) == {100_000_000}
    img = rd.read_image(frames[5])
    assert img.shape == (192, 256, 3)
    cam = CameraModel.load(rd.camera_yaml)
    assert (cam.width, cam.height, cam.tilt_deg, cam.height_m) == (256, 192, 30.0, 0.6)
    assert np.abs(cam.dist).sum() > 0                   # a real, distorted lens
    assert check_bundle(bundle) == []                   # closed with a manifest, like a daemon run
    assert rd.manifest()["counts"]["frames"] == len(frames)


def test_odometry_carries_bias_and_noise_truth_does_not(bundle):
    rd = BundleReader(bundle)
    speed = rd.speed()
    truth = load_truth(bundle / "sim")
    dt = np.diff(speed["t_ns"]) / 1e9
    assert np.allclose(dt, 0.05)                        # 20 Hz
    last_t = truth.frames["t_ns"][-1]
    odo_d = np.interp(last_t, speed["t_ns"], speed["distance_m"])
    true_d = truth.frames["distance_m"][-1]
    assert odo_d / true_d == pytest.approx(1.02, abs=0.006)
    cruise = speed["speed_mps"][speed["t_ns"] > speed["t_ns"][0] + 1.5e9]
    assert cruise.mean() == pytest.approx(0.51, abs=0.003) and 0.002 < cruise.std() < 0.007


def test_truth_matches_the_frames(bundle):
    rd = BundleReader(bundle)
    truth = load_truth(bundle / "sim")
    assert list(truth.frames["t_ns"]) == [f.t_ns for f in rd.frames()]
    assert truth.frames["distance_m"][-1] <= 1.5 + 1e-6 <= truth.frames["distance_m"][-1] + 0.06
    assert np.all(np.diff(truth.frames["x_m"]) >= 0)
    meta = json.loads((bundle / "sim" / "road.json").read_text())
    assert meta["resolution_mm"] == 2.0 and meta["camera"]["width"] == 256
    lo, hi = truth.x_range_m
    assert lo <= 0.0 and hi >= 1.5 + 0.9                # what the camera saw ahead at the end
    tex, mask = truth.texture(0.0, 2.0)
    assert tex.shape == (800, 1000, 3) and mask.shape == (800, 1000)
    assert mask.any()
    assert truth.cracks and truth.cracks[0]["parent"] == -1
    x, y, h = truth.pose_at(int(truth.frames["t_ns"][10]))
    assert x == pytest.approx(truth.frames["x_m"][10])


def test_truth_texture_outside_the_recorded_stretch(bundle):
    truth = load_truth(bundle / "sim")
    with pytest.raises(BundleError, match="outside the recorded truth"):
        truth.texture(10.0, 11.0)


def test_cli_writes_a_bundle_and_prints_its_path(tmp_path, capsys):
    cfg = tmp_path / "rover.yaml"
    cfg.write_text("camera: {width: 160, height: 120}\nsim: {road: {length_m: 4.0, width_m: 1.0, resolution_mm: 3.0}}\n")
    assert main(["--distance", "0.3", "--out", str(tmp_path / "b"), "--config", str(cfg)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(tmp_path / "b")
    assert len(BundleReader(tmp_path / "b").frames()) > 5


def test_cli_reports_bad_config_and_exits_1(tmp_path, capsys):
    cfg = tmp_path / "rover.yaml"
    cfg.write_text("sim: {road: {lenght_m: 4.0}}\n")
    assert main(["--distance", "1", "--out", str(tmp_path / "b"), "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert "sim.road.lenght_m" in err and str(cfg) in err


def test_refuses_a_non_empty_output_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("precious")
    with pytest.raises(BundleError, match="not empty"):
        render_bundle(load_config(None, OVER), tmp_path, 1.0)
    assert (tmp_path / "keep.txt").read_text() == "precious"


def test_refuses_a_drive_longer_than_the_road(tmp_path):
    with pytest.raises(ConfigError, match="sim.road.length_m"):
        render_bundle(load_config(None, OVER), tmp_path / "b", 10.0)
    with pytest.raises(ConfigError, match="positive"):
        render_bundle(load_config(None, OVER), tmp_path / "b", 0.0)


def test_load_truth_bad_input(tmp_path, bundle):
    with pytest.raises(BundleError, match="missing"):
        load_truth(tmp_path)
    d = tmp_path / "t"
    d.mkdir()
    (d / "road.json").write_text('{"format": "something else"}')
    (d / "cracks.json").write_text('{"cracks": []}')
    with pytest.raises(BundleError, match="not a simulator ground-truth"):
        load_truth(d)
    (d / "road.json").write_text((bundle / "sim" / "road.json").read_text())
    (d / "frames.csv").write_text("seq,t_ns\n1,2\n")
    with pytest.raises(BundleError, match="header must be"):
        load_truth(d)
    (d / "frames.csv").write_text(",".join(FRAME_COLS) + "\n1,2,x,0,0,0,0,0,0\n")
    with pytest.raises(BundleError, match="bad row"):
        load_truth(d)
    (d / "road.json").write_text("{not json")
    with pytest.raises(BundleError, match="unreadable"):
        load_truth(d)


def test_torn_last_truth_line_is_skipped(tmp_path, bundle):
    d = tmp_path / "t"
    d.mkdir()
    for name in ("road.json", "cracks.json"):
        (d / name).write_text((bundle / "sim" / name).read_text())
    text = (bundle / "sim" / "frames.csv").read_text()
    (d / "frames.csv").write_text(text + "99,123,0.5")
    assert len(load_truth(d).frames) == len(text.splitlines()) - 1


def test_truth_export_failure_is_reported_not_lost(tmp_path):
    from drivers.camera_sim import SimCamera
    from drivers.sim.offline import VirtualClock
    from drivers.sim.vehicle import SimVehicle
    cfg = load_config(None, {**OVER, "sim": {**OVER["sim"], "truth_dir": str(tmp_path / "truth")}})
    clock = VirtualClock()
    vehicle = SimVehicle(cfg.sim.motor, clock=clock)
    cam = SimCamera(cfg, vehicle, clock=clock, pace=False)
    cam.start()
    cam.capture(1.0)
    (tmp_path / "truth" / "road").rmdir()                 # the export folder vanishes mid-run
    (tmp_path / "truth" / "road").write_text("not a folder")
    with pytest.raises(BundleError, match="ground truth"):
        cam.close()
    lines = (tmp_path / "truth" / "frames.csv").read_text().splitlines()
    assert len(lines) == 2                                 # the pose log written so far is kept


def test_imu_option_writes_the_simulated_gyros_pose_csv(tmp_path, bundle):
    """imu=True: pose.csv (read by BundleReader.pose) with the sim gyro's heading, which drifts off
    the truth by its integrated bias; without it no pose.csv, as before."""
    from drivers.sim.imu import SimImu
    from drivers.sim.vehicle import SimVehicle
    cfg = load_config(None, OVER)
    b = render_bundle(cfg, tmp_path / "run", distance_m=1.5, speed_mps=0.5, imu=True)
    assert BundleReader(bundle).pose() is None
    pose = BundleReader(b).pose()
    assert pose is not None and len(pose) > 40 and (np.diff(pose["t_ns"]) > 0).all()
    assert np.allclose(pose["cam_tilt_deg"], 30.0)
    truth = load_truth(b / "sim").frames
    true_h = np.interp(pose["t_ns"], truth["t_ns"], truth["heading_rad"])
    err = pose["heading_rad"] - true_h
    # the same gyro as a run's `pose.imu: sim`: its error model, seeded by the road seed
    from drivers.sim.offline import T0_NS
    imu = SimImu(SimVehicle(cfg.sim.motor, seed=cfg.sim.road.seed), seed=cfg.sim.road.seed,
                 bias_drift_rad_per_s=cfg.pose.sim_imu_bias_drift_rad_per_s, noise_rad=cfg.pose.sim_imu_noise_rad,
                 t0_ns=T0_NS)
    drift = np.array([imu.heading_error_rad(int(t)) for t in pose["t_ns"]])
    assert abs(drift[-1]) > 1e-4
    resid = err - drift                     # what is left is the white noise
    assert 0.5e-3 < resid.std() < 2e-3 and abs(resid.mean()) < 0.5e-3
    # dead reckoning along that heading: x follows the odometry distance
    speed = BundleReader(b).speed()
    assert pose["x_m"][-1] == pytest.approx(speed["distance_m"][-1] - speed["distance_m"][0], rel=0.01)
