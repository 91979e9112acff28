"""kill -9 of a running `rover run` at random moments: bundle readable, no frame lost that the daemon
had reported recorded, repairable."""
import os
import random
import re
import signal
import subprocess
import sys
import time

import pytest
import yaml

from daemon_support import NotifySocket
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from vision.camera_model import CameraModel


def _config(tmp_path, out):
    cfg = {"camera": {"width": 320, "height": 240, "fps": 10.0, "stall_timeout_s": 2.0},
           "operator": {"console": {"backend": "none"}},
           "run": {"autostart": True, "speed_mps": 1.0, "out_dir": str(out), "min_free_mb": 1.0},
           "vision": {"enabled": False},
           "sim": {"motor": {"accel_mps2": 4.0}, "road": {"length_m": 60.0, "resolution_mm": 2.0}}}
    p = tmp_path / "crash.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _reported_frames(ns: NotifySocket) -> int:
    """The most frames the daemon's STATUS lines said it had recorded (run_frames)."""
    counts = [int(m.group(1)) for msg in list(ns.messages)
              if (m := re.search(r"\brun_frames=(\d+)", msg.get("STATUS", "")))]
    return max(counts, default=0)


def _rover(*args):
    return subprocess.run([sys.executable, "-m", "rover.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kill_9_mid_run_loses_at_most_the_frame_in_flight_and_repair_makes_it_sound(tmp_path, seed):
    out = tmp_path / "runs"
    cfg = _config(tmp_path, out)
    ns = NotifySocket(tmp_path)                     # reads every datagram, as systemd does
    env = dict(os.environ, NOTIFY_SOCKET=ns.path)
    p = subprocess.Popen([sys.executable, "-m", "rover.cli", "run", "--config", str(cfg)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        # a random moment of the run: from its first recorded frames to a few seconds in
        deadline = time.monotonic() + 120
        while _reported_frames(ns) < 1 and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(random.Random(seed).uniform(0.0, 3.0))
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
        p.stderr.close()
        ns.close()
    ready = any(m.get("READY") == "1" for m in ns.messages)
    reported = _reported_frames(ns)                 # what the daemon said it had recorded
    assert p.returncode == -signal.SIGKILL
    (bundle,) = out.iterdir()

    # readable as it is, with no partial file visible under a real name
    rd = BundleReader(bundle)
    frames = rd.frames()
    for rec in frames:
        assert rd.read_image(rec).shape == (240, 320, 3)
    names = {f.name for f in (bundle / "frames").iterdir() if not f.name.startswith(".")}
    assert names >= {rec.file.split("/")[1] for rec in frames}
    rd.speed(), rd.pose(), rd.events(), CameraModel.load(rd.camera_yaml)
    # every frame the daemon had reported recorded (STATUS run_frames, sent after each frame's
    # frames.csv line) is on disk: the kill lost at most the frame being encoded. (A time bound,
    # "the last frame on disk at most 1 s before the kill", fails where the machine starved the
    # daemon itself for seconds: seen under a 0.2-CPU quota.)
    assert ready and reported >= 1
    assert len(frames) >= reported, (len(frames), reported)
    assert [r.index for r in frames] == list(range(len(frames)))
    assert any("manifest.json: missing" in s for s in check_bundle(bundle))

    r = _rover("bundle", "repair", str(bundle))
    assert r.returncode == 0, r.stdout + r.stderr
    r = _rover("bundle", "check", str(bundle))
    assert r.returncode == 0, r.stdout + r.stderr
    assert not [f for f in bundle.rglob("*") if f.name.endswith(".tmp")]
    man = BundleReader(bundle).manifest()
    assert man["stop_reason"] == "interrupted (repaired)" and man["counts"]["frames"] == len(frames)
