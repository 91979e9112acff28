"""BundleWriter on real files: layout, crash leftovers, check and repair, disk limits."""
import json
import subprocess
import sys

import numpy as np
import pytest

from drivers.base import Frame, Odometry, Pose
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.bundle_repair import rehash_bundle, repair_bundle
from rover.cli import main as rover_main
from core.errors import BundleError, DiskFullError
from rover.session import BundleWriter
from vision.camera_model import CameraModel


def _frame(i, w=160, h=120):
    rng = np.random.default_rng(i)
    return Frame(seq=i, t_ns=1_000_000_000 + i * 100_000_000,
                 image=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), exposure_us=2000, analogue_gain=2.0)


def _writer(tmp_path, **kw):
    return BundleWriter(tmp_path / "runs", "rover01", CameraModel.default(160, 120), {"vehicle": {"id": "rover01"}}, **kw)


def _fill(w, n=5):
    for i in range(n):
        w.write_frame(_frame(i))
        w.log_speed(Odometry(t_ns=_frame(i).t_ns, speed_mps=0.5, distance_m=0.05 * i))
        w.log_pose(Pose(_frame(i).t_ns, 0.05 * i, 0.0, 0.0, 30.0))
    w.log_event("state", state="RUNNING", reason="test")


def test_written_bundle_is_sound_and_readable(tmp_path):
    with _writer(tmp_path) as w:
        _fill(w)
    man = w.manifest
    assert w.path.parent == tmp_path / "runs" and w.path.name.endswith("_rover01")
    assert check_bundle(w.path) == []
    rd = BundleReader(w.path)
    assert [f.file for f in rd.frames()] == [f"frames/{i:06d}.jpg" for i in range(5)]
    assert rd.read_image(rd.frames()[2]).shape == (120, 160, 3)
    assert rd.speed()["distance_m"][-1] == pytest.approx(0.2)
    assert rd.pose()["x_m"][4] == pytest.approx(0.2)
    assert rd.events()[0]["event"] == "state" and "utc" in rd.events()[0]
    assert CameraModel.load(rd.camera_yaml).width == 160
    assert man["counts"]["frames"] == 5 and man["vehicle"] == "rover01"
    assert set(man["files"]) >= {"frames.csv", "speed.csv", "pose.csv", "events.jsonl",
                                  "camera.yaml", "config.yaml", "frames/000004.jpg"}
    assert (w.path / "frames.csv").read_text().splitlines()[0] == "index,t_ns,file,seq,exposure_us,analogue_gain"


def test_two_bundles_in_the_same_second_get_distinct_folders(tmp_path):
    a, b = _writer(tmp_path), _writer(tmp_path)
    assert a.path != b.path
    a.close(); b.close()
    assert check_bundle(a.path) == [] and check_bundle(b.path) == []


def test_writing_after_close_is_refused(tmp_path):
    w = _writer(tmp_path)
    w.close()
    with pytest.raises(BundleError, match="closed"):
        w.write_frame(_frame(0))


def test_unwritable_output_folder_is_a_bundle_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(BundleError, match="cannot create"):
        BundleWriter(tmp_path / "file" / "runs", "r", CameraModel.default(160, 120), {})


def test_crashed_writer_leftovers_fail_check_and_repair_fixes_them(tmp_path):
    w = _writer(tmp_path)
    _fill(w)
    root = w.path                            # never closed: as after kill -9
    (root / "frames" / ".000005.jpg.tmp").write_bytes(b"\xff\xd8partial")
    with (root / "speed.csv").open("a") as fh:
        fh.write("1500000000,0.5")           # torn tail
    problems = check_bundle(root)
    assert any("temporary" in p for p in problems) and any("manifest.json: missing" in p for p in problems)
    actions = repair_bundle(root)
    assert any("removed temporary" in a for a in actions)
    assert any("torn last line of speed.csv" in a for a in actions)
    assert check_bundle(root) == []
    man = json.loads((root / "manifest.json").read_text())
    assert man["stop_reason"] == "interrupted (repaired)" and man["counts"]["frames"] == 5
    assert man["vehicle"] == "rover01" and man["start_utc"]
    assert len(BundleReader(root).frames()) == 5


def test_repair_drops_rows_whose_frame_is_gone_and_refuses_non_bundles(tmp_path):
    with _writer(tmp_path) as w:
        _fill(w)
    (w.path / "frames" / "000003.jpg").unlink()
    assert any("listed in frames.csv but missing" in p for p in check_bundle(w.path))
    assert any("dropped 1" in a for a in repair_bundle(w.path))
    assert check_bundle(w.path) == []
    assert [f.index for f in BundleReader(w.path).frames()] == [0, 1, 2, 4]
    with pytest.raises(BundleError, match="not a bundle"):
        repair_bundle(tmp_path / "nothing-here")


def test_tampered_file_fails_check_and_rehash_keeps_metadata(tmp_path):
    with _writer(tmp_path) as w:
        _fill(w)
    (w.path / "config.yaml").write_text("vehicle: {id: other}\n")
    assert any("sha256 differs" in p for p in check_bundle(w.path))
    (w.path / "sim").mkdir()
    (w.path / "sim" / "truth.csv").write_text("a\n")
    man = rehash_bundle(w.path, stop_reason="distance reached")
    assert check_bundle(w.path) == []
    assert man["stop_reason"] == "distance reached" and "sim/truth.csv" in man["files"]
    assert man["counts"]["frames"] == 5


def test_max_run_mb_raises_disk_full(tmp_path):
    w = _writer(tmp_path)
    _fill(w)
    w.check_space(min_free_mb=0, max_run_mb=10)
    with pytest.raises(DiskFullError, match="max_run_mb"):
        w.check_space(min_free_mb=0, max_run_mb=w.bytes_written / 2e6)
    with pytest.raises(DiskFullError, match="min_free_mb"):
        w.check_space(min_free_mb=1e12, max_run_mb=0)
    w.close()


def test_cli_check_and_repair_exit_codes(tmp_path, capsys):
    w = _writer(tmp_path)
    _fill(w)
    assert rover_main(["bundle", "check", str(w.path)]) == 1
    assert "manifest.json: missing" in capsys.readouterr().out
    assert rover_main(["bundle", "repair", str(w.path)]) == 0
    assert rover_main(["bundle", "check", str(w.path)]) == 0
    assert rover_main(["bundle", "check", str(tmp_path / "nope")]) == 1


def test_cli_runs_as_a_program(tmp_path):
    with _writer(tmp_path) as w:
        _fill(w, 2)
    r = subprocess.run([sys.executable, "-m", "rover.cli", "bundle", "check", str(w.path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().endswith(": ok")
