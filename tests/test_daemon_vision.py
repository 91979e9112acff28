"""The capture -> vision hand-off: bounded, never blocking, drops counted; vision errors fault the daemon."""
import logging
import os
import threading
import time

import numpy as np
import pytest

import rover.daemon as daemon_mod
from daemon_support import DaemonThread, fast_config
from drivers.base import Frame, Odometry, Pose
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.daemon import State
from core.errors import VisionError
from rover.vision_worker import VisionWorker


def _item(i):
    return (Frame(i, i * 100_000_000, np.zeros((8, 8, 3), np.uint8), 2000, 2.0),
            Odometry(i * 100_000_000, 0.5, 0.05 * i), Pose(i * 100_000_000, 0.05 * i, 0.0, 0.0, 30.0))


class GatedConsumer:
    """Processes a frame only when the test opens the gate: vision that is behind."""

    def __init__(self):
        self.gate = threading.Event()
        self.seen = []
        self.closed = False

    def process(self, frame, odometry, pose):
        self.gate.wait(10)
        self.seen.append(frame.seq)

    def close(self):
        self.closed = True


def test_full_queue_drops_and_counts_without_blocking():
    events = []
    consumer = GatedConsumer()
    w = VisionWorker(consumer, maxsize=3, log_event=lambda name, **kw: events.append((name, kw)))
    accepted = [w.submit(*_item(i)) for i in range(10)]
    # one frame is inside process(), three wait in the queue, the rest are dropped
    assert accepted.count(True) in (3, 4) and w.dropped == accepted.count(False)
    assert events and events[0][0] == "dropped" and events[0][1]["total"] == 1
    consumer.gate.set()
    w.close()
    assert consumer.closed and len(consumer.seen) == accepted.count(True)
    assert w.submitted == 10 and w.processed + w.dropped == 10
    assert consumer.seen == sorted(consumer.seen)


class FailingConsumer:
    def __init__(self, fail_at):
        self.fail_at = fail_at
        self.n = 0

    def process(self, frame, odometry, pose):
        self.n += 1
        if self.n == self.fail_at:
            raise ValueError("homography is singular")

    def close(self):
        pass


def test_an_error_in_vision_is_kept_and_reraised():
    w = VisionWorker(FailingConsumer(2), maxsize=4)
    for i in range(4):
        w.submit(*_item(i))
    deadline = time.monotonic() + 5
    while w.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(VisionError, match="homography is singular") as ei:
        w.raise_if_failed()
    assert isinstance(ei.value.__cause__, ValueError)
    w.close()


def test_daemon_faults_when_vision_fails_mid_run(tmp_path, monkeypatch):
    monkeypatch.setattr(daemon_mod, "make_onboard_vision", lambda *a, **k: FailingConsumer(3))
    cfg = fast_config(tmp_path)
    with DaemonThread(cfg) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.join()
    assert isinstance(dt.error, VisionError) and dt.daemon.state == State.FAULT
    (bundle,) = dt.daemon.bundles
    assert check_bundle(bundle) == []
    rd = BundleReader(bundle)
    assert [e["error"] for e in rd.events() if e["event"] == "fault"] == ["VisionError"]
    assert [c.command for c in dt.hw.sim.motor_server.history].count("STOP") >= 1


class CrackReportingConsumer:
    """Vision that reports one crack on its first frame, as the on-board detector does."""

    def __init__(self, notify):
        self.notify, self.sent = notify, False

    def process(self, frame, odometry, pose):
        if not self.sent:
            self.sent = True
            self.notify("crack 1 at chainage 0.10 m, lateral +0.02 m, ~0.05 m long (conf 0.90)")

    def close(self):
        pass


def test_each_crack_reaches_the_operator_but_logs_at_debug(tmp_path, monkeypatch, caplog):
    """The per-crack messages go to the operator's console; in the log they are DEBUG, so a terminal
    at INFO shows the progress line and the summary, not one line per crack (issue 13)."""
    monkeypatch.setattr(daemon_mod, "make_onboard_vision",
                        lambda cfg, bundle, model, log_event, notify: CrackReportingConsumer(notify))
    told = []
    cfg = fast_config(tmp_path, run={"distance_m": 0.3, "speed_mps": 0.5})
    with caplog.at_level(logging.DEBUG, logger="rover.daemon"):
        with DaemonThread(cfg, exit_after_runs=1) as dt:
            real = dt.hw.operator.notify
            monkeypatch.setattr(dt.hw.operator, "notify", lambda m: (told.append(m), real(m)))
            dt.hw.sim.button.tap(0.1)
            dt.join(60)
    assert dt.error is None, dt.error
    crack = [r for r in caplog.records if "at chainage" in r.getMessage()]
    assert len(crack) == 1 and crack[0].levelno == logging.DEBUG
    assert any(r.levelno == logging.INFO and "run started" in r.getMessage() for r in caplog.records)
    assert [m for m in told if "at chainage" in m] == [crack[0].getMessage()]


def test_run_with_real_onboard_stitching(tmp_path):
    cfg = fast_config(tmp_path, vision={"enabled": True, "detect": {"enabled": False}},
                      camera={"width": 320, "height": 240}, run={"distance_m": 1.0, "speed_mps": 0.5})
    with DaemonThread(cfg, exit_after_runs=1) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.join(120)
    assert dt.error is None, dt.error
    bundle = dt.daemon.bundles[0]
    assert check_bundle(bundle) == []
    man = BundleReader(bundle).manifest()
    assert man["counts"]["vision_submitted"] == man["counts"]["frames"]
    assert "strip/strip.json" in man["files"]
    notes = [e for e in BundleReader(bundle).events() if e["event"] == "note"]
    assert any(e.get("message") == "strip closed" for e in notes)


@pytest.mark.skipif(not hasattr(os, "setpriority") or not os.path.isdir("/proc/self/task"),
                    reason="per-thread niceness is Linux-only")
def test_vision_threads_yield_the_cpu_to_capture():
    from rover.vision_worker import VISION_NICE
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    consumer = GatedConsumer()
    w = VisionWorker(consumer, maxsize=2)
    w.submit(*_item(0))                       # the thread is running (niced itself first)
    deadline = time.monotonic() + 2
    while os.getpriority(os.PRIO_PROCESS, w._thread.native_id) != VISION_NICE and time.monotonic() < deadline:
        time.sleep(0.01)
    assert os.getpriority(os.PRIO_PROCESS, w._thread.native_id) == VISION_NICE
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice   # capture keeps its level
    consumer.gate.set()
    w.close()
