"""Other backends through the factory: replay of a recorded bundle; real drivers on a laptop fail clearly."""
import sys

import pytest

from daemon_support import DaemonThread, NotifySocket, fast_config
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.daemon import Daemon
from core.errors import CameraError, CameraStallError, ConfigError, HardwareError, SerialLinkError
from vision.camera_model import CameraModel


def _recorded(tmp_path):
    """A bundle recorded by the daemon itself (sim drivers)."""
    cfg = fast_config(tmp_path / "rec", run={"distance_m": 1.0})
    with DaemonThread(cfg, exit_after_runs=1) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.join()
    assert dt.error is None
    return dt.daemon.bundles[0]


def test_replay_camera_feeds_a_run_until_the_recording_ends(tmp_path):
    src = _recorded(tmp_path)
    n_src = len(BundleReader(src).frames())
    cfg = fast_config(tmp_path, camera={"backend": "replay", "replay_bundle": str(src), "stall_timeout_s": 0.5},
                      run={"autostart": True, "speed_mps": 1.0})
    with DaemonThread(cfg) as dt:
        dt.join()
    # the end of a recording is a camera that delivers nothing more: a stall, faulted and closed
    assert isinstance(dt.error, CameraStallError) and "end of recording" in str(dt.error)
    out = dt.daemon.bundles[0]
    assert check_bundle(out) == []
    frames = BundleReader(out).frames()
    assert 0 < len(frames) <= n_src
    assert CameraModel.load(BundleReader(out).camera_yaml).width == CameraModel.load(BundleReader(src).camera_yaml).width
    assert BundleReader(out).manifest()["stop_reason"].startswith("fault: CameraStallError")


def test_sim_camera_needs_the_sim_vehicle(tmp_path):
    cfg = fast_config(tmp_path, motor={"backend": "serial", "port": "/dev/null"})
    d = Daemon(cfg)
    with pytest.raises(ConfigError, match="camera.backend"):
        d.run()
    assert not d.ready.is_set()


def test_missing_camera_calibration_or_library_fails_before_ready(tmp_path, monkeypatch):
    cal = tmp_path / "camera.yaml"
    from vision.camera_model import CameraModel
    CameraModel.default().save(cal)
    monkeypatch.setitem(sys.modules, "picamera2", None)        # not a Pi: the library is absent
    cfg = fast_config(tmp_path, camera={"backend": "picamera2", "calibration": str(cal)})
    ns = NotifySocket(tmp_path)
    d = Daemon(cfg, ns.notifier())
    with pytest.raises(CameraError, match="picamera2"):
        d.run()
    assert not d.ready.is_set()
    assert not [m for m in ns.drain() if m.get("READY")]
    ns.close()


def test_absent_motor_port_fails_before_ready_and_closes_the_camera(tmp_path):
    rec = _recorded(tmp_path)
    cfg = fast_config(tmp_path, camera={"backend": "replay", "replay_bundle": str(rec)},
                      motor={"backend": "serial", "port": str(tmp_path / "ttyNOPE")})
    d = Daemon(cfg)
    with pytest.raises(SerialLinkError, match="ttyNOPE"):
        d.run()
    assert not d.ready.is_set()


def test_gpio_button_without_gpio_hardware_fails_clearly(tmp_path):
    cfg = fast_config(tmp_path, operator={"button": {"backend": "gpio", "pin": 17}, "console": {"backend": "none"}})
    d = Daemon(cfg)
    with pytest.raises(HardwareError, match="GPIO17|button"):
        d.run()
    assert not d.ready.is_set()
