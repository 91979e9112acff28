"""Picamera2 driver against a scriptable stand-in ``picamera2`` module (no camera here)."""
from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from drivers.camera_picamera2 import Picamera2Camera
from core.config import load_config
from core.errors import CameraError, CameraStallError
from vision.camera_model import CameraModel


class FakeRequest:
    def __init__(self, image, metadata, fail_array=False):
        self.image, self.metadata, self.fail_array = image, metadata, fail_array
        self.released = 0

    def make_array(self, name):
        assert name == "main"
        if self.fail_array:
            raise RuntimeError("dma buffer gone")
        return self.image

    def get_metadata(self):
        return dict(self.metadata)

    def release(self):
        self.released += 1


class FakePicamera2:
    """Delivers a scripted list: FakeRequest, "timeout", or an exception to raise.

    Like picamera2 on a recent libcamera: ``camera_controls`` lists ExposureTimeMode, the
    sensor mode is the one asked for, AWB gains converge, manual exposure is applied."""
    script: list = []
    opened: list = []
    open_error: Exception | None = None
    camera_controls: dict = {}
    sensor_mode_given: tuple | None = None       # what libcamera picks instead, when set
    exposure_ignored = False                    # auto exposure stays on (AeEnable ignored)
    crop = (0, 0, 3280, 2464)

    def __init__(self):
        if FakePicamera2.open_error is not None:
            raise FakePicamera2.open_error
        self.calls: list = []
        self.config = None
        self.controls = None
        FakePicamera2.opened.append(self)

    def create_video_configuration(self, main=None, sensor=None, buffer_count=None, controls=None):
        return {"main": main, "sensor": sensor, "buffer_count": buffer_count, "controls": controls}

    def camera_configuration(self):
        size = FakePicamera2.sensor_mode_given or self.config["sensor"]["output_size"]
        return {"main": self.config["main"], "sensor": {"output_size": size, "bit_depth": 10}}

    def capture_metadata(self):
        self.metadata_reads = getattr(self, "metadata_reads", 0) + 1
        awb = (self.controls or {}).get("AwbEnable", True)
        gains = (1.5 + 0.02 * self.metadata_reads, 1.7) if awb else self.controls["ColourGains"]
        exposure = 9000 if FakePicamera2.exposure_ignored else self.controls["ExposureTime"]
        return {"ExposureTime": exposure, "ColourGains": gains, "ScalerCrop": FakePicamera2.crop}

    def configure(self, config):
        self.config = config

    def set_controls(self, controls):
        self.controls = {**(self.controls or {}), **controls}
        self.calls.append(("set_controls", dict(controls)))

    def start(self):
        self.calls.append("start")

    def stop(self):
        self.calls.append("stop")

    def close(self):
        self.calls.append("close")

    def capture_request(self, wait=None):
        assert wait is False
        return FakePicamera2.script.pop(0)

    def wait(self, job, timeout=None):
        self.calls.append(("wait", timeout))
        if job == "timeout":
            raise TimeoutError
        if isinstance(job, Exception):
            raise job
        return job


@pytest.fixture
def fake(monkeypatch):
    mod = types.ModuleType("picamera2")
    mod.Picamera2 = FakePicamera2
    monkeypatch.setitem(sys.modules, "picamera2", mod)
    FakePicamera2.script, FakePicamera2.opened, FakePicamera2.open_error = [], [], None
    FakePicamera2.camera_controls = {"ExposureTimeMode": (0, 1, 0), "AnalogueGainMode": (0, 1, 0)}
    FakePicamera2.sensor_mode_given, FakePicamera2.exposure_ignored = None, False
    return FakePicamera2


@pytest.fixture
def cfg(tmp_path):
    CameraModel.default(1600, 1200).save(tmp_path / "camera.yaml")
    return load_config(None, {"camera": {"backend": "picamera2", "calibration": str(tmp_path / "camera.yaml"),
                                         "width": 800, "height": 600, "fps": 10.0, "sensor_size": [1640, 1232],
                                         "exposure_us": 1500, "analogue_gain": 2.5}})


def request(ts_ns, exposure_us=1500, **kw):
    md = {"SensorTimestamp": ts_ns, "ExposureTime": exposure_us, "AnalogueGain": 2.5}
    return FakeRequest(np.full((600, 800, 3), 7, np.uint8), md, **kw)


def test_configures_fixed_exposure_and_frame_rate(fake, cfg):
    with Picamera2Camera(cfg) as cam:
        cam.start()
        pc = fake.opened[0]
        assert pc.config["main"] == {"size": (800, 600), "format": "RGB888"}
        assert pc.config["sensor"] == {"output_size": (1640, 1232), "bit_depth": 10}     # mode pinned
        first = pc.calls[0][1]
        assert first == {"ExposureTimeMode": 1, "AnalogueGainMode": 1, "ExposureTime": 1500, "AnalogueGain": 2.5,
                         "FrameDurationLimits": (100000, 100000), "AwbEnable": True}
        # AWB settled, then locked at the gains it reached
        assert pc.calls[2] == ("set_controls", {"AwbEnable": False, "ColourGains": cam.colour_gains})
        assert cam.colour_gains == (1.5 + 0.02 * 15, 1.7) and cam.scaler_crop == (0, 0, 3280, 2464)
        model = cam.camera_model()
        assert (model.width, model.height) == (800, 600)             # calibration scaled from 1600x1200
    assert pc.calls[-2:] == ["stop", "close"]


def test_older_libcamera_gets_aeenable_and_fixed_gains_are_set_at_once(fake, cfg):
    fake.camera_controls = {"AeEnable": (False, True, True)}
    cfg.camera.colour_gains = (2.1, 1.4)
    with Picamera2Camera(cfg) as cam:
        cam.start()
        first = fake.opened[0].calls[0][1]
        assert first["AeEnable"] is False and "ExposureTimeMode" not in first
        assert first["AwbEnable"] is False and first["ColourGains"] == (2.1, 1.4)
        assert [c for c in fake.opened[0].calls if c[0] == "set_controls"] == [("set_controls", first)]


def test_what_the_calibration_relies_on_is_checked_on_the_running_camera(fake, cfg, tmp_path):
    fake.exposure_ignored = True
    with Picamera2Camera(cfg) as cam:
        with pytest.raises(CameraError, match="exposure 9000 us, asked for 1500 us"):
            cam.start()
    fake.exposure_ignored = False
    fake.sensor_mode_given = (3280, 2464)
    with Picamera2Camera(cfg) as cam:
        with pytest.raises(CameraError, match=r"sensor mode \(3280, 2464\)"):
            cam.start()
    fake.sensor_mode_given = None
    cfg.camera.scaler_crop = (0, 0, 3280, 2464)
    fake.crop = (0, 256, 3280, 1952)
    with Picamera2Camera(cfg) as cam:
        with pytest.raises(CameraError, match="ScalerCrop"):
            cam.start()
    fake.crop = (0, 0, 3280, 2464)
    cfg.camera.sensor_size = (0, 0)
    with pytest.raises(CameraError, match="camera.sensor_size is not set"):
        Picamera2Camera(cfg)
    cfg.camera.sensor_size = (1640, 1232)
    CameraModel.default(1920, 1080).save(tmp_path / "wide.yaml")         # 16:9 against 4:3 frames
    cfg.camera.calibration = tmp_path / "wide.yaml"
    with pytest.raises(CameraError, match="another aspect ratio"):
        Picamera2Camera(cfg)


def test_timestamps_are_exposure_starts_and_requests_released(fake, cfg):
    reqs = [request(1_000_000_000), request(1_100_000_000), request(1_400_000_000, exposure_us=1000)]
    fake.script = list(reqs)
    with Picamera2Camera(cfg) as cam:
        cam.start()
        frames = [cam.capture(0.5) for _ in range(3)]
    assert [f.t_ns for f in frames] == [1_000_000_000 - 1_500_000, 1_100_000_000 - 1_500_000,
                                       1_400_000_000 - 1_000_000]
    assert [f.seq for f in frames] == [0, 1, 4]                     # 300 ms gap: two frames dropped
    assert frames[2].exposure_us == 1000 and frames[0].analogue_gain == 2.5
    assert frames[0].image.shape == (600, 800, 3)
    assert [r.released for r in reqs] == [1, 1, 1]
    assert ("wait", 0.5) in fake.opened[0].calls


def test_release_even_when_the_request_is_bad(fake, cfg):
    broken = request(5, fail_array=True)
    no_ts = FakeRequest(np.zeros((600, 800, 3), np.uint8), {"ExposureTime": 1500})
    wrong = FakeRequest(np.zeros((10, 10, 3), np.uint8), {"SensorTimestamp": 9})
    fake.script = [broken, no_ts, wrong]
    with Picamera2Camera(cfg) as cam:
        cam.start()
        with pytest.raises(CameraError, match="dma buffer gone"):
            cam.capture(0.5)
        with pytest.raises(CameraError, match="SensorTimestamp"):
            cam.capture(0.5)
        with pytest.raises(CameraError, match="shape"):
            cam.capture(0.5)
    assert broken.released == no_ts.released == wrong.released == 1


def test_timeout_is_a_stall_and_failures_are_wrapped(fake, cfg):
    fake.script = ["timeout", RuntimeError("libcamera: device lost")]
    with Picamera2Camera(cfg) as cam:
        cam.start()
        with pytest.raises(CameraStallError):
            cam.capture(0.2)
        with pytest.raises(CameraError, match="device lost") as e:
            cam.capture(0.2)
        assert isinstance(e.value.__cause__, RuntimeError)


def test_missing_module_is_a_clear_camera_error(monkeypatch, cfg):
    monkeypatch.setitem(sys.modules, "picamera2", None)             # import picamera2 -> ImportError
    with pytest.raises(CameraError, match="picamera2 module is not installed"):
        Picamera2Camera(cfg)


def test_open_failure_and_bad_settings(fake, cfg, tmp_path):
    fake.open_error = RuntimeError("no cameras available")
    with pytest.raises(CameraError, match="no cameras available"):
        Picamera2Camera(cfg)
    fake.open_error = None
    slow = load_config(None, {"camera": {"backend": "picamera2", "calibration": str(cfg.camera.calibration),
                                         "fps": 30.0, "exposure_us": 50000, "sensor_size": [1640, 1232]}})
    with Picamera2Camera(slow) as cam:
        with pytest.raises(CameraError, match="does not fit a frame period"):
            cam.start()
    missing = load_config(None, {"camera": {"backend": "picamera2", "calibration": str(tmp_path / "nope.yaml"),
                                            "sensor_size": [1640, 1232]}})
    with pytest.raises(CameraError, match="nope.yaml"):
        Picamera2Camera(missing)
    with Picamera2Camera(cfg) as cam:
        with pytest.raises(CameraError, match="before start"):
            cam.capture(0.1)
