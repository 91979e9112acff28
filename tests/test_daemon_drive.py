"""`rover drive --sim`: the main job from a cold start, as `make demo` runs it (shorter)."""
import re
import subprocess
import sys
from pathlib import Path

from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.cli import main as rover_main
from core.errors import ConfigError


def test_drive_sim_prints_the_bundle_path_last_with_ground_truth_inside(tmp_path):
    out = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "rover.cli", "drive", "--sim", "--distance", "1.5", "--out", str(out),
                        "--vision.enabled", "false", "--run.speed-mps", "1.5", "--camera.width", "320",
                        "--camera.height", "240", "--sim.road.resolution-mm", "2", "--sim.motor.accel-mps2", "4"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    bundle = Path(r.stdout.strip().splitlines()[-1])
    assert bundle.parent == out and bundle.is_dir()
    assert check_bundle(bundle) == []
    rd = BundleReader(bundle)
    man = rd.manifest()
    assert man["stop_reason"] == "distance reached"
    assert rd.speed()["distance_m"][-1] >= 1.5
    assert (bundle / "sim" / "frames.csv").is_file() and "sim/frames.csv" in man["files"]
    assert not [p for p in out.iterdir() if p.name.startswith(".sim-truth")]
    assert "simulated operator console on /dev/pts/" in r.stderr
    # a progress line while driving (distance of the target, frames) and a closing paragraph
    assert re.search(r"rover drive: \d+\.\d/1\.5 m, \d+ frames", r.stderr)
    assert re.search(rf"rover drive: {bundle.name}: .* stopped: distance reached; \d+ frames", r.stderr)


def test_drive_without_sim_is_refused(tmp_path, capsys):
    assert rover_main(["drive", "--distance", "1", "--out", str(tmp_path)]) == 1
    assert "--sim" in capsys.readouterr().err
