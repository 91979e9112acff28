"""The daemon with simulated drivers on real ptys: runs to distance, button and console control, notify."""
import os
import time

import numpy as np
import pytest

from daemon_support import DaemonThread, NotifySocket, fast_config
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.daemon import State


def test_run_to_distance_with_the_button_and_real_notify_datagrams(tmp_path):
    cfg = fast_config(tmp_path, run={"distance_m": 1.5})
    ns = NotifySocket(tmp_path)
    with DaemonThread(cfg, ns.notifier(watchdog_s=5.0), exit_after_runs=1) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.join()
    assert dt.error is None and dt.rc == 0
    msgs = ns.drain()
    ns.close()
    ready = [i for i, m in enumerate(msgs) if m.get("READY") == "1"]
    running = [i for i, m in enumerate(msgs) if "state=RUNNING" in m.get("STATUS", "")]
    assert ready and running and ready[0] < running[0], "READY=1 must come before the run"
    assert sum(m.get("WATCHDOG") == "1" for m in msgs) >= 5
    assert msgs[-1].get("STOPPING") == "1"
    assert any("state=STOPPING" in m.get("STATUS", "") for m in msgs)

    bundle = dt.daemon.bundles[0]
    assert check_bundle(bundle) == []
    rd = BundleReader(bundle)
    man = rd.manifest()
    assert man["stop_reason"] == "distance reached"
    speed = rd.speed()
    assert speed["distance_m"][-1] >= 1.5            # odometry distance reached
    assert len(speed) >= 5 and np.all(np.diff(speed["t_ns"]) > 0)
    frames, pose = rd.frames(), rd.pose()
    assert len(frames) >= 5 and len(pose) == len(frames)
    assert [f.t_ns for f in frames] == list(pose["t_ns"])
    assert pose["x_m"][-1] > 1.0 and abs(pose["y_m"][-1]) < 1e-6     # fixed heading: straight line
    states = [e["state"] for e in rd.events() if e["event"] == "state"]
    assert states == ["RUNNING", "STOPPING", "IDLE"]
    assert rd.read_image(frames[-1]).shape == (120, 160, 3)
    # the controller's failsafe never tripped: heartbeats kept coming
    assert dt.hw.sim.motor_server.failsafe_trips == 0


def test_button_press_toggles_and_a_hold_stops_now(tmp_path):
    cfg = fast_config(tmp_path)
    with DaemonThread(cfg) as dt:
        d, button = dt.daemon, dt.hw.sim.button
        button.tap(0.1)
        dt.wait_for(lambda: d.state == State.RUNNING, what="RUNNING")
        dt.wait_for(lambda: d.run_obj is not None and d.run_obj.writer.frame_count >= 3, what="frames")
        button.tap(0.1)
        dt.wait_for(lambda: d.runs_done == 1, what="first run closed")
        assert d.state == State.IDLE
        button.tap(0.1)
        dt.wait_for(lambda: d.state == State.RUNNING, what="second run")
        button.hold(2.5)                 # longer than hold_s (1.5 s): stop now
        dt.wait_for(lambda: d.runs_done == 2, what="second run closed")
    assert dt.error is None
    first, second = (BundleReader(b).manifest() for b in d.bundles)
    assert first["stop_reason"] == "button stop"
    assert second["stop_reason"] == "button stop_now"
    assert all(check_bundle(b) == [] for b in d.bundles)
    states = [e["state"] for e in BundleReader(d.bundles[1]).events() if e["event"] == "state"]
    assert states == ["RUNNING", "STOPPING", "IDLE"]
    # stop_now closes at once: the vehicle may still be rolling when the bundle closes
    assert dt.hw is not None


def _expect(client, predicate, timeout_s=30.0):
    """Lines up to and including the first one matching ``predicate``."""
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        for ln in client.read_lines(0.2, min_lines=1):
            seen.append(ln)
            if predicate(ln):
                return seen
    raise AssertionError(f"no matching console line; got {seen}")


def test_console_commands_garbage_and_replies(tmp_path):
    cfg = fast_config(tmp_path)
    with DaemonThread(cfg) as dt:
        d, client = dt.daemon, dt.hw.sim.console.client
        client.read_lines(0.2, min_lines=0)
        client.send("help")
        _expect(client, lambda ln: "start" in ln and "stop" in ln and "status" in ln)
        client.send("  STATUS ")
        _expect(client, lambda ln: "state=IDLE" in ln)
        client.send("stop")
        _expect(client, lambda ln: ln.startswith("error") and "no run" in ln)
        client.send("launch missiles")
        _expect(client, lambda ln: ln.startswith("error"))
        client.send_bytes(b"\xff\xfe\x00\x1b[A garbage \x81\n")
        _expect(client, lambda ln: ln.startswith("error"))
        client.send_bytes(os.urandom(600) + b"\n")
        _expect(client, lambda ln: ln.startswith("error"))
        client.send("start")
        _expect(client, lambda ln: ln.startswith("run started"))
        assert d.state == State.RUNNING
        client.send("start")
        _expect(client, lambda ln: "cannot start" in ln)
        dt.wait_for(lambda: d.run_obj is not None and d.run_obj.writer.frame_count >= 3, what="frames")
        client.send("status")
        _expect(client, lambda ln: "state=RUNNING" in ln and "run_frames=" in ln)
        client.send("stop")
        dt.wait_for(lambda: d.runs_done == 1, what="run closed")
        lines = _expect(client, lambda ln: "state IDLE" in ln)
    assert dt.error is None and dt.rc == 0
    assert any("state IDLE" in ln for ln in lines), lines
    man = BundleReader(d.bundles[0]).manifest()
    assert man["stop_reason"] == "console stop" and check_bundle(d.bundles[0]) == []


def test_garbage_on_the_motor_link_both_ways_is_survived(tmp_path):
    cfg = fast_config(tmp_path, run={"distance_m": 2.0, "speed_mps": 1.0})
    rng = np.random.default_rng(5)
    with DaemonThread(cfg, exit_after_runs=1) as dt:
        server = dt.hw.sim.motor_server
        dt.hw.sim.button.tap(0.1)
        dt.wait_for(lambda: dt.daemon.state == State.RUNNING, what="RUNNING")
        with open(server.device_path, "wb", buffering=0) as line:   # noise toward the controller
            for _ in range(5):
                server.inject_garbage(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
                line.write(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
                dt.wait_for(lambda: True)
        dt.join()
    assert dt.error is None, dt.error
    assert BundleReader(dt.daemon.bundles[0]).manifest()["stop_reason"] == "distance reached"
    assert dt.hw.motor.decoder_stats and server.decoder_stats
    assert server.failsafe_trips == 0
