"""A restart while the controller stayed powered: its failsafe is latched when the daemon
comes up (issue 15, item 2). The first run must start, not fault on odometry sampled
before its own SET_SPEED was acknowledged."""
import contextlib
import time

import rover.daemon as daemon_mod
from daemon_support import DaemonThread, fast_config
from drivers.factory import open_hardware
from drivers.motor_protocol import Status
from rover.daemon import Daemon, State


def _open_with_tripped_controller(cfg, stack: contextlib.ExitStack):
    """The real sim hardware, with the controller's failsafe latched as after RestartSec."""
    hw = open_hardware(cfg, stack)
    hw.motor.read_odometry()            # arms the failsafe; then nothing for longer than its timeout
    while not hw.sim.motor_server.failsafe_trips:
        time.sleep(0.01)
    assert hw.motor.read_odometry().motors_enabled is False
    return hw


def _slow_model_load(*args, **kwargs):
    time.sleep(0.3)                     # as loading the detector model: heartbeats go on meanwhile
    return None


def test_first_runs_after_a_restart_with_the_failsafe_latched_do_not_fault(tmp_path, monkeypatch):
    monkeypatch.setattr(daemon_mod, "make_onboard_vision", _slow_model_load)
    # slow heartbeats and quick frames: a frame recorded right after SET_SPEED meets the
    # newest odometry sample from before it (motors disabled)
    cfg = fast_config(tmp_path, camera={"fps": 30.0}, motor={"heartbeat_hz": 1.0, "failsafe_timeout_s": 5.0})
    dt = DaemonThread(cfg)
    dt.daemon = Daemon(cfg, None, open_devices=_open_with_tripped_controller)
    with dt:
        assert not dt.hw.sim.motor_server.status & Status.MOTORS_ENABLED
        for n in (1, 2):
            dt.hw.sim.button.tap(0.1)
            dt.wait_for(lambda: dt.daemon.run_obj is not None and dt.daemon.run_obj.writer.frame_count >= 20,
                        what=f"run {n} with frames")
            assert dt.daemon.state == State.RUNNING
            dt.hw.sim.button.tap(0.1)                           # toggles: stop
            dt.wait_for(lambda: dt.daemon.state == State.IDLE, what=f"run {n} stopped")
            # the next run starts from a tripped controller again
            server = dt.hw.sim.motor_server
            with server._lock:
                server._motors_enabled, server._failsafe_latched = False, True
    assert dt.error is None, dt.error
    assert dt.daemon.runs_done == 2
    assert dt.daemon.fault is None
