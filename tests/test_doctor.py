"""`rover doctor` (issue 15): exit 0 only when a run can start; each check against real
files, devices (a pty as the UART) and the fake picamera2 module of the driver tests."""
import os
import sys
import types

import pytest

from rover.cli import main as rover_main
from core.config import load_config
from rover.doctor import (FAIL, OK, System, check_camera, check_clock, check_disk, check_uart, check_unit,
                          parse_timespan_s, run_checks)
from drivers.sim.pty import PtyPair
from test_camera_picamera2 import FakePicamera2
from vision.camera_model import CameraModel

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _statuses(checks):
    return [c.status for c in checks]


def test_doctor_passes_on_the_sim_config(capsys, tmp_path):
    rc = rover_main(["doctor", "--config", os.path.join(REPO, "config", "rover.yaml")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "a run can start" in out and "FAIL" not in out
    names = {line.split()[1] for line in out.splitlines()[:-1]}
    assert {"camera", "uart", "console", "gpio", "groups", "model", "disk", "clock", "unit"} <= names


def test_doctor_fails_on_the_pi_config_here(capsys):
    rc = rover_main(["doctor", "--config", os.path.join(REPO, "config", "pi.yaml"),
                     "--unit", os.path.join(REPO, "systemd", "rover.service")])
    out = capsys.readouterr().out
    assert rc == 1 and "FAIL  uart" in out and "would not start" in out
    assert "ok    unit     WatchdogSec=5" in out          # the shipped unit and pi.yaml agree


def _pi_cfg(tmp_path, **camera):
    CameraModel.default(800, 600).save(tmp_path / "camera.yaml")
    return load_config(None, {"camera": {"backend": "picamera2", "calibration": str(tmp_path / "camera.yaml"),
                                         "width": 800, "height": 600, "fps": 10.0, "sensor_size": [1640, 1232],
                                         "exposure_us": 1500, **camera},
                              "run": {"out_dir": "/var/lib/rover/runs"}})


@pytest.fixture
def fake_picamera2(monkeypatch):
    mod = types.ModuleType("picamera2")
    mod.Picamera2 = FakePicamera2
    monkeypatch.setitem(sys.modules, "picamera2", mod)
    FakePicamera2.script, FakePicamera2.opened, FakePicamera2.open_error = [], [], None
    FakePicamera2.camera_controls = {"ExposureTimeMode": (0, 1, 0)}
    FakePicamera2.sensor_mode_given, FakePicamera2.exposure_ignored = None, False
    FakePicamera2.sensor_modes = [{"size": (1640, 1232)}, {"size": (3280, 2464)}]
    yield FakePicamera2
    del FakePicamera2.sensor_modes


def test_camera_check_reports_mode_crop_exposure_and_fails_what_is_wrong(tmp_path, fake_picamera2):
    checks = check_camera(_pi_cfg(tmp_path))
    assert _statuses(checks)[0] == OK and "sensor mode (1640, 1232)" in checks[0].message
    assert "AWB locked" in checks[0].message
    fake_picamera2.exposure_ignored = True
    assert FAIL in _statuses(check_camera(_pi_cfg(tmp_path)))
    fake_picamera2.exposure_ignored = False
    bad = check_camera(_pi_cfg(tmp_path, sensor_size=[1920, 1080]))
    assert bad[0].status == FAIL and "not a mode of this sensor: 1640x1232, 3280x2464" in bad[0].message


def test_uart_check_on_a_real_tty_and_the_pi_overlay(tmp_path):
    with PtyPair() as pty:
        cfg = load_config(None, {"motor": {"backend": "serial", "port": pty.device_path}})
        ok = check_uart(cfg, System())          # no user rover here: the group rule does not apply
        assert _statuses(ok) == [OK] and os.path.realpath(pty.device_path) in ok[0].message
        assert "does not exist" in check_uart(load_config(None, {"motor": {"backend": "serial",
                                                                         "port": str(tmp_path / "x")}}),
                                              System())[0].message
    # the overlay rules, on boot files of our own (ttyAMA0 itself is not on this machine)
    from rover.doctor import _check_uart_overlay
    from pathlib import Path
    boot = tmp_path / "boot"
    boot.mkdir()
    (boot / "config.txt").write_text("enable_uart=1\n")
    (boot / "cmdline.txt").write_text("console=serial0,115200 console=tty1 root=PARTUUID=x\n")
    model = tmp_path / "model"
    model.write_text("Raspberry Pi 4 Model B Rev 1.4\0")
    sysm = System(boot_dirs=(boot,), model_file=model)
    msgs = " ".join(c.message for c in _check_uart_overlay(Path("/dev/ttyAMA0"), sysm))
    assert "Bluetooth" in msgs and "kernel console" in msgs
    (boot / "config.txt").write_text("enable_uart=1\ndtoverlay=disable-bt\n")
    (boot / "cmdline.txt").write_text("console=tty1 root=PARTUUID=x\n")
    assert _statuses(_check_uart_overlay(Path("/dev/ttyAMA0"), sysm)) == [OK]
    model.write_text("Raspberry Pi 5 Model B Rev 1.0\0")
    (boot / "config.txt").write_text("dtoverlay=disable-bt\n")
    assert "uart0=on" in _check_uart_overlay(Path("/dev/ttyAMA0"), sysm)[0].message


def test_unit_check_paths_and_watchdog(tmp_path):
    cfg = load_config(os.path.join(REPO, "config", "pi.yaml"))
    shipped = check_unit(cfg, System(unit=__import__("pathlib").Path(REPO, "systemd", "rover.service")))
    assert FAIL not in _statuses(shipped)
    old = tmp_path / "old.service"
    old.write_text("[Service]\nStateDirectory=rover\nReadWritePaths=/var/lib/rover/runs\nWatchdogSec=2\n")
    msgs = " ".join(c.message for c in check_unit(cfg, System(unit=old)) if c.status == FAIL)
    assert "226/NAMESPACE" in msgs and "WatchdogSec=2" in msgs
    assert parse_timespan_s("1min 30s") == 90 and parse_timespan_s("500ms") == 0.5 and parse_timespan_s("5") == 5


def test_disk_and_clock(tmp_path):
    assert check_disk(load_config(None, {"run": {"out_dir": str(tmp_path / "a" / "b"), "min_free_mb": 1}}))[0].status == OK
    assert check_disk(load_config(None, {"run": {"out_dir": str(tmp_path), "min_free_mb": 1e6}}))[0].status == FAIL
    flag = tmp_path / "synchronized"
    assert check_clock(System(timesync_flag=flag))[0].status == "warn"
    flag.write_text("")
    assert check_clock(System(timesync_flag=flag))[0].status == OK
    assert check_clock(System(timesync_flag=flag), now_s=0.0)[0].status == FAIL       # 1970: never set


def test_run_checks_never_raises_for_a_broken_check(tmp_path, monkeypatch):
    import rover.doctor as D
    monkeypatch.setattr(D, "check_disk", lambda cfg: (_ for _ in ()).throw(PermissionError("denied")))
    checks = run_checks(load_config(None, {}), System())
    assert any(c.name == "doctor" and c.status == FAIL and "denied" in c.message for c in checks)
