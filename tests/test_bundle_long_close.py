"""Closing a long run (issue 15, item 5): files are hashed as they are written, so close()
reads no frame back; a bundle left without a manifest is told apart from a live one."""
import hashlib
import os
import subprocess
import sys

import numpy as np

import core.bundle as bundle_mod
from drivers.base import Frame, Odometry
from rover.bundle_check import check_bundle
from rover.bundle_lock import BundleLock
from rover.session import BundleWriter
from vision.camera_model import CameraModel

N_FRAMES = 10_000          # 17 min at 10 fps; the spy below would catch one frame read back as well


def _writer(tmp_path):
    return BundleWriter(tmp_path / "runs", "rover01", CameraModel.default(16, 12), {"vehicle": {"id": "rover01"}},
                        sync_interval_s=3600.0)


def test_closing_a_long_run_reads_no_frame_back(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (12, 16, 3), dtype=np.uint8) for _ in range(8)]
    w = _writer(tmp_path)
    for i in range(N_FRAMES):
        w.write_frame(Frame(seq=i, t_ns=i * 100_000_000, image=images[i % 8], exposure_us=2000, analogue_gain=2.0))
        if i % 10 == 0:
            w.log_speed(Odometry(t_ns=i * 100_000_000, speed_mps=0.5, distance_m=0.05 * i))
    read_back = []
    real_sha = bundle_mod.sha256_file
    monkeypatch.setattr(bundle_mod, "sha256_file", lambda p, *a, **k: read_back.append(p) or real_sha(p, *a, **k))
    man = w.close("distance reached")
    monkeypatch.undo()
    # only the few small files are read back (camera/config yaml, the four logs), no frame
    assert sorted(p.name for p in read_back) == ["camera.yaml", "config.yaml", "events.jsonl", "frames.csv",
                                                 "pose.csv", "speed.csv"]
    assert man["counts"]["frames"] == N_FRAMES
    assert len([k for k in man["files"] if k.startswith("frames/")]) == N_FRAMES
    # and every hash recorded while writing is the file's real hash
    assert check_bundle(w.path) == []


def test_a_log_changed_behind_the_writer_is_hashed_from_disk(tmp_path):
    w = _writer(tmp_path)
    w.log_event("note", message="x")
    with open(w.path / "events.jsonl", "ab") as fh:       # another writer appended: sizes differ
        fh.write(b'{"event":"other"}\n')
    man = w.close()
    want = hashlib.sha256((w.path / "events.jsonl").read_bytes()).hexdigest()
    assert man["files"]["events.jsonl"]["sha256"] == want
    assert check_bundle(w.path) == []


def test_the_bundle_folder_is_locked_while_the_writer_lives(tmp_path):
    w = _writer(tmp_path)
    with BundleLock(w.path) as other:
        assert other.try_acquire() is False
    w.close()
    with BundleLock(w.path) as other:
        assert other.try_acquire() is True


def test_a_killed_writer_leaves_the_lock_free(tmp_path):
    code = ("import sys, os\nfrom pathlib import Path\nfrom rover.session import BundleWriter\n"
            "from vision.camera_model import CameraModel\n"
            "w = BundleWriter(Path(sys.argv[1]), 'rover01', CameraModel.default(16, 12), {})\n"
            "print(w.path, flush=True)\nsys.stdin.read()\nos._exit(9)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "runs")], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    path = proc.stdout.readline().strip()
    with BundleLock(path) as lk:
        assert lk.try_acquire() is False        # alive: a run being recorded
    proc.stdin.close()
    assert proc.wait(timeout=120) == 9
    assert not os.path.exists(os.path.join(path, "manifest.json"))
    with BundleLock(path) as lk:
        assert lk.try_acquire() is True         # dead: abandoned, repairable


def test_close_keeps_ticking_while_the_manifest_is_written(tmp_path, monkeypatch):
    import threading
    w = _writer(tmp_path)
    release = threading.Event()
    real = bundle_mod.write_manifest
    import rover.session as session_mod

    def slow_manifest(*args):
        assert release.wait(30)               # as a slow SD card: done only after some ticks
        return real(*args)

    monkeypatch.setattr(session_mod, "write_manifest", slow_manifest)
    ticks = []

    def tick():
        ticks.append(1)
        if len(ticks) >= 3:
            release.set()

    man = w.close("x", tick=tick)
    assert len(ticks) >= 3 and man["stop_reason"] == "x" and check_bundle(w.path) == []


def test_a_manifest_failure_on_the_helper_thread_reaches_the_caller(tmp_path, monkeypatch):
    import errno

    import pytest

    import rover.session as session_mod
    from core.errors import DiskFullError
    w = _writer(tmp_path)

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(session_mod, "write_manifest", full)
    with pytest.raises(DiskFullError, match="manifest.json"):
        w.close("x", tick=lambda: None)
    with BundleLock(w.path) as other:
        assert other.try_acquire() is True     # released for rover-upload's repair
