"""Faults: lost motor link, camera stall, full disk, bad vision config -> motors stopped, bundle closed, FAULT."""
import contextlib
import shutil
import subprocess
import sys
import time
import uuid

import pytest
import yaml

from daemon_support import DaemonThread, NotifySocket, fast_config
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.daemon import Daemon, State
from core.errors import CameraStallError, DiskFullError, MotorLinkLostError, VisionError


def _start_run(dt, min_frames=3):
    dt.hw.sim.button.tap(0.1)
    dt.wait_for(lambda: dt.daemon.run_obj is not None and dt.daemon.run_obj.writer.frame_count >= min_frames,
                what="a run with frames")
    return dt.daemon.run_obj.writer.path


def _assert_fault_closed(bundle, error_name):
    assert check_bundle(bundle) == []
    rd = BundleReader(bundle)
    faults = [e for e in rd.events() if e["event"] == "fault"]
    assert faults and faults[0]["error"] == error_name
    assert rd.events()[-1]["state"] == "FAULT"
    assert rd.manifest()["stop_reason"].startswith(f"fault: {error_name}")


def test_severed_motor_link_trips_the_controller_failsafe_and_faults(tmp_path):
    cfg = fast_config(tmp_path, motor={"failsafe_timeout_s": 0.3})
    ns = NotifySocket(tmp_path)
    with DaemonThread(cfg, ns.notifier()) as dt:
        bundle = _start_run(dt)
        server, vehicle = dt.hw.sim.motor_server, dt.hw.sim.vehicle
        assert vehicle.state_at().speed_mps > 1.0
        t_cut = time.monotonic_ns()
        server.sever()
        dt.join()
    assert isinstance(dt.error, MotorLinkLostError)
    assert dt.daemon.state == State.FAULT
    # the controller stopped the vehicle by itself, within its timeout (+ its 2 ms poll, + what a
    # starved machine delays its thread)
    assert server.failsafe_trips == 1
    assert (server.failsafe_trip_t_ns[0] - t_cut) / 1e9 <= cfg.motor.failsafe_timeout_s + 0.3
    assert vehicle.state_at().speed_mps == 0.0
    _assert_fault_closed(bundle, "MotorLinkLostError")
    statuses = [m.get("STATUS", "") for m in ns.drain()]
    ns.close()
    assert any("state=FAULT" in s and "MotorLinkLostError" in s for s in statuses)


def test_camera_stall_stops_the_motors_and_faults(tmp_path):
    cfg = fast_config(tmp_path, camera={"stall_timeout_s": 0.5})
    with DaemonThread(cfg) as dt:
        bundle = _start_run(dt)
        dt.hw.sim.camera.stall(3.0)
        dt.join()
    assert isinstance(dt.error, CameraStallError)
    stops = [c for c in dt.hw.sim.motor_server.history if c.command == "STOP"]
    assert stops, "the daemon must command the motors to stop"
    deadline = time.monotonic() + 3
    while dt.hw.sim.vehicle.state_at().speed_mps > 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert dt.hw.sim.vehicle.state_at().speed_mps == 0.0
    _assert_fault_closed(bundle, "CameraStallError")


def test_bundle_size_limit_is_a_disk_full_fault(tmp_path):
    cfg = fast_config(tmp_path, run={"max_run_mb": 0.05})
    with DaemonThread(cfg) as dt:
        bundle = _start_run(dt, min_frames=1)
        dt.join()
    assert isinstance(dt.error, DiskFullError) and "max_run_mb" in str(dt.error)
    _assert_fault_closed(bundle, "DiskFullError")


@contextlib.contextmanager
def tiny_tmpfs(mnt, size: str):
    """A real filesystem of ``size`` mounted at ``mnt`` (skips where mounting is not allowed)."""
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tiny filesystem here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_tiny_filesystem_fills_up_and_faults_with_the_bundle_sound(tmp_path):
    with tiny_tmpfs(tmp_path / "tiny", "3m") as mnt:
        cfg = fast_config(tmp_path, run={"out_dir": str(mnt / "runs"), "min_free_mb": 1.0},
                          camera={"width": 320, "height": 240, "jpeg_quality": 100})
        with DaemonThread(cfg) as dt:
            bundle = _start_run(dt, min_frames=1)
            dt.join(60)
        assert isinstance(dt.error, DiskFullError) and "min_free_mb" in str(dt.error)
        assert shutil.disk_usage(mnt).free > 0
        _assert_fault_closed(bundle, "DiskFullError")


def test_no_run_starts_without_free_space(tmp_path):
    cfg = fast_config(tmp_path, run={"min_free_mb": 1e6})
    with DaemonThread(cfg) as dt:
        client = dt.hw.sim.console.client
        client.send("start")
        deadline = time.monotonic() + 3
        lines = []
        while time.monotonic() < deadline and not any("cannot start" in ln for ln in lines):
            lines += client.read_lines(0.2)
        assert any("cannot start" in ln and "min_free_mb" in ln for ln in lines), lines
        assert dt.daemon.state == State.IDLE and dt.daemon.bundles == []
    assert dt.error is None


def test_vision_enabled_but_unusable_refuses_to_start(tmp_path, monkeypatch):
    # vision/onboard.py present but its detector module missing: a clear error before READY
    monkeypatch.setitem(sys.modules, "vision.detect_worker", None)
    cfg = fast_config(tmp_path, vision={"enabled": True}, run={"autostart": True})
    d = Daemon(cfg)
    with pytest.raises(VisionError, match="detect"):
        d.run()
    assert d.state == State.FAULT
    (bundle,) = d.bundles
    _assert_fault_closed(bundle, "VisionError")


def _write_cfg(tmp_path, **sections):
    base = yaml.safe_load(open(tmp_path / "base.yaml")) if (tmp_path / "base.yaml").exists() else {}
    base.update(sections)
    p = tmp_path / f"cfg-{uuid.uuid4().hex[:6]}.yaml"
    p.write_text(yaml.safe_dump(base))
    return p


def test_rover_run_exits_non_zero_on_a_fault_and_zero_on_sigterm(tmp_path):
    common = {"camera": {"width": 160, "height": 120, "stall_timeout_s": 1.0},
              "operator": {"console": {"backend": "none"}},
              "vision": {"enabled": False},
              "sim": {"motor": {"accel_mps2": 8.0}, "road": {"length_m": 30.0, "resolution_mm": 2.0}}}
    full = _write_cfg(tmp_path, **common, run={"autostart": True, "speed_mps": 2.0, "max_run_mb": 0.05,
                                                "out_dir": str(tmp_path / "a"), "min_free_mb": 1.0})
    r = subprocess.run([sys.executable, "-m", "rover.cli", "run", "--config", str(full)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    assert "DiskFullError" in r.stderr and "max_run_mb" in r.stderr
    (bundle,) = (tmp_path / "a").iterdir()
    _assert_fault_closed(bundle, "DiskFullError")

    ok = _write_cfg(tmp_path, **common, run={"autostart": True, "speed_mps": 1.0,
                                              "out_dir": str(tmp_path / "b"), "min_free_mb": 1.0})
    p = subprocess.Popen([sys.executable, "-m", "rover.cli", "run", "--config", str(ok)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            csvs = list((tmp_path / "b").glob("*/frames.csv"))
            if csvs and len(csvs[0].read_text().splitlines()) > 5:
                break
            time.sleep(0.1)
        p.terminate()                              # SIGTERM, as systemctl stop does
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-2000:]
    (bundle,) = (tmp_path / "b").iterdir()
    assert check_bundle(bundle) == []
    assert BundleReader(bundle).manifest()["stop_reason"] == "SIGTERM"


def test_enospc_mid_frame_is_a_disk_full_fault_and_repair_works_once_there_is_room(tmp_path):
    with tiny_tmpfs(tmp_path / "full", "2m") as mnt:
        cfg = fast_config(tmp_path, run={"out_dir": str(mnt / "runs"), "min_free_mb": 0.0},
                          camera={"width": 320, "height": 240, "jpeg_quality": 100})
        with DaemonThread(cfg) as dt:
            bundle = _start_run(dt, min_frames=1)
            dt.join(60)
        assert isinstance(dt.error, DiskFullError) and "no space left" in str(dt.error)
        rd = BundleReader(bundle)                   # readable as it is, every listed frame whole
        frames = rd.frames()
        assert frames and all(rd.read_image(f) is not None for f in frames)
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True, capture_output=True)
        from rover.bundle_repair import repair_bundle
        repair_bundle(bundle)
        assert check_bundle(bundle) == []
        assert len(BundleReader(bundle).frames()) == len(frames)
