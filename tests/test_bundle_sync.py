"""The bundle's periodic fsync runs on a thread of its own: a slow card's fsync never holds up
write_frame (the main loop: capture, watchdog, motor heartbeat), and a failing one is raised."""
import errno
import os
import threading
import time

import pytest

import rover.session as session_mod
from core.errors import BundleError, DiskFullError
from rover.bundle_check import check_bundle
from test_bundle_writer import _frame, _writer


def test_a_slow_fsync_does_not_hold_up_the_frames(tmp_path, monkeypatch):
    real_fsync = os.fsync
    in_sync, release, sync_returned = threading.Event(), threading.Event(), threading.Event()

    def slow_fsync(fd):             # a worn SD card: the periodic fsync takes until released
        if threading.current_thread().name == "bundle-sync":
            in_sync.set()
            release.wait(60)
            sync_returned.set()
        real_fsync(fd)
    monkeypatch.setattr(session_mod.os, "fsync", slow_fsync)
    w = _writer(tmp_path, sync_interval_s=0.05)
    try:
        assert in_sync.wait(10), "no periodic sync started"
        for i in range(20):                  # all while the sync thread is stuck in its fsync
            w.write_frame(_frame(i))
            w.log_event("note", message=f"frame {i}")
        # had a write waited for the sync, it could only have gone on once the fsync returned
        assert not sync_returned.is_set() and w.frame_count == 20
    finally:
        release.set()
    w.close("test over")
    assert check_bundle(w.path) == []


def test_syncs_run_every_interval_and_stop_at_close(tmp_path):
    w = _writer(tmp_path, sync_interval_s=0.05)
    w.write_frame(_frame(0))
    deadline = time.monotonic() + 20
    while w.syncs < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.syncs >= 3
    w.close("test over")
    n = w.syncs
    time.sleep(0.2)
    assert w.syncs == n and not w._syncer.alive


def test_a_writer_dropped_without_close_lets_its_sync_thread_end(tmp_path):
    import gc
    w = _writer(tmp_path, sync_interval_s=0.02)
    syncer = w._syncer
    del w
    gc.collect()
    deadline = time.monotonic() + 20
    while syncer.alive and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not syncer.alive


@pytest.mark.parametrize("code, error, words", [(errno.EIO, BundleError, "fsync failed"),
                                                (errno.ENOSPC, DiskFullError, "no space left")])
def test_a_failing_fsync_is_raised_on_the_next_write(tmp_path, monkeypatch, code, error, words):
    real_fsync = os.fsync
    failed = threading.Event()

    def failing_fsync(fd):
        if threading.current_thread().name == "bundle-sync":
            failed.set()
            raise OSError(code, os.strerror(code))
        real_fsync(fd)
    monkeypatch.setattr(session_mod.os, "fsync", failing_fsync)
    w = _writer(tmp_path, sync_interval_s=0.05)
    w.write_frame(_frame(0))
    assert failed.wait(10)
    time.sleep(0.05)                          # the thread has recorded it
    with pytest.raises(error, match=words):
        w.write_frame(_frame(1))
    with pytest.raises(error):
        w.log_event("note", message="after the failure")
    with pytest.raises(error):
        w.close("fault")                      # the bundle is closed, the failure still said
    assert w.closed and (w.path / "manifest.json").exists()
