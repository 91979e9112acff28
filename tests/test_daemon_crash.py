"""kill -9 of a running `rover run` at random moments: bundle readable, <= 1 s of frames lost, repairable."""
import os
import random
import signal
import socket
import subprocess
import sys
import time

import pytest
import yaml

from rover.bundle import BundleReader, check_bundle


def _config(tmp_path, out):
    cfg = {"camera": {"width": 320, "height": 240, "fps": 10.0, "stall_timeout_s": 2.0},
           "operator": {"console": {"backend": "none"}},
           "run": {"autostart": True, "speed_mps": 1.0, "out_dir": str(out), "min_free_mb": 1.0},
           "vision": {"enabled": False},
           "sim": {"motor": {"accel_mps2": 4.0}, "road": {"length_m": 60.0, "resolution_mm": 2.0}}}
    p = tmp_path / "crash.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _rover(*args):
    return subprocess.run([sys.executable, "-m", "rover.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kill_9_mid_run_loses_at_most_a_second_and_repair_makes_it_sound(tmp_path, seed):
    out = tmp_path / "runs"
    cfg = _config(tmp_path, out)
    sock_path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    env = dict(os.environ, NOTIFY_SOCKET=sock_path)
    p = subprocess.Popen([sys.executable, "-m", "rover.cli", "run", "--config", str(cfg)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        srv.settimeout(60)
        while b"READY=1" not in srv.recv(4096):
            pass
        srv.close()                              # later notifications are dropped, never blocking
        # a random moment of the run: from its first frames to a few seconds in
        deadline = time.monotonic() + 30
        while not list(out.glob("*/frames.csv")) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(random.Random(seed).uniform(0.0, 3.0))
        t_kill_ns = time.monotonic_ns()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
        p.stderr.close()
    assert p.returncode == -signal.SIGKILL
    (bundle,) = out.iterdir()

    # readable as it is, with no partial file visible under a real name
    rd = BundleReader(bundle)
    frames = rd.frames()
    for rec in frames:
        assert rd.read_image(rec).shape == (240, 320, 3)
    names = {f.name for f in (bundle / "frames").iterdir() if not f.name.startswith(".")}
    assert names >= {rec.file.split("/")[1] for rec in frames}
    rd.speed(), rd.pose(), rd.events(), rd.camera()
    if frames:
        # the last frame on disk was exposed at most one second before the kill
        assert (t_kill_ns - frames[-1].t_ns) / 1e9 <= 1.0, "more than the last second of frames lost"
    assert any("manifest.json: missing" in s for s in check_bundle(bundle))

    r = _rover("bundle", "repair", str(bundle))
    assert r.returncode == 0, r.stdout + r.stderr
    r = _rover("bundle", "check", str(bundle))
    assert r.returncode == 0, r.stdout + r.stderr
    assert not [f for f in bundle.rglob("*") if f.name.endswith(".tmp")]
    man = BundleReader(bundle).manifest()
    assert man["stop_reason"] == "interrupted (repaired)" and man["counts"]["frames"] == len(frames)
