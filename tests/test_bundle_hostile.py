"""Hostile and broken bundles (issue 16): links out of the bundle, YAML alias bombs, NaN and
inf in the logs, reversed clocks, frame files outside the bundle, a camera model of another size."""
from __future__ import annotations

import hashlib
import json
import os

import pytest

from core.bundle import BundleReader, write_manifest
from rover.bundle_check import check_bundle
from rover.bundle_repair import repair_bundle
from core.errors import BundleError, ConfigError
from rover.upload.client import BundleUploader
from rover.upload.local import delete_delivered
from rover.upload.state import UploadState
from test_bundle_reader import make_minimal
from vision.camera_model import CameraModel

BOMB = "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n"
               for p, c in zip("abcdefgh", "bcdefghi"))
BOMB = "a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + BOMB      # 10^9 leaves in 400 bytes


def _secret(tmp_path):
    s = tmp_path / "outside" / "secret.txt"
    s.parent.mkdir(parents=True)
    s.write_text("not yours\n")
    return s


def _manifest_listing(root, rels):
    files = {rel: {"sha256": hashlib.sha256((root / rel).read_bytes()).hexdigest(),
                   "bytes": (root / rel).stat().st_size} for rel in rels}
    (root / "manifest.json").write_text(json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover01",
                                                    "files": files}))


def test_a_linked_file_is_refused_by_check_repair_manifest_and_upload(tmp_path):
    root = make_minimal(tmp_path / "20261214T060000Z_rover01")
    secret = _secret(tmp_path)
    (root / "frames" / "passwd.jpg").symlink_to(secret)
    with pytest.raises(BundleError, match="symbolic link"):
        repair_bundle(root)
    with pytest.raises(BundleError, match="symbolic link"):
        write_manifest(root, {"vehicle": "rover01"})
    # a manifest that lists the link (as an old `repair` wrote it): check and the uploader refuse
    _manifest_listing(root, ["frames.csv", "speed.csv", "camera.yaml", "frames/passwd.jpg"]
                      + [f"frames/{i:06d}.jpg" for i in range(3)])
    problems = check_bundle(root)
    assert problems and any("symbolic link" in p for p in problems)
    up = BundleUploader(root, "http://127.0.0.1:9/", "tok-rover01-0123456789abcdef", max_failures=1)
    with pytest.raises(BundleError, match="symbolic link"):
        up.upload()
    assert secret.read_text() == "not yours\n"


def test_delete_after_confirm_never_reaches_through_a_linked_folder(tmp_path):
    root = make_minimal(tmp_path / "20261214T060000Z_rover01")
    outside = tmp_path / "outside"
    os.rename(root / "frames", outside)
    (root / "frames").symlink_to(outside, target_is_directory=True)
    st = UploadState(server="http://x/", manifest_sha256="0" * 64, state="delivered",
                     confirmed={f"frames/{i:06d}.jpg": "0" * 64 for i in range(3)} | {"speed.csv": "0" * 64})
    with pytest.raises(BundleError, match="symbolic link"):
        delete_delivered(root, st)
    assert sorted(p.name for p in outside.iterdir()) == [f"{i:06d}.jpg" for i in range(3)]


def test_camera_yaml_alias_bomb_is_refused_quickly(tmp_path):
    root = make_minimal(tmp_path / "b")
    (root / "camera.yaml").write_text(BOMB)
    with pytest.raises(BundleError, match="expands to more than"):
        CameraModel.load(BundleReader(root).camera_yaml)
    assert any("expands to more than" in p for p in check_bundle(root))


def test_config_alias_bomb_is_refused_without_printing_the_value(tmp_path):
    from core.configschema import load_yaml
    p = tmp_path / "rover.yaml"
    p.write_text(BOMB)
    with pytest.raises(ConfigError, match="expands to more than") as e:
        load_yaml(p)
    assert len(str(e.value)) < 300


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN"])
def test_speed_csv_with_nan_or_inf_is_an_error_naming_the_line(tmp_path, value):
    root = make_minimal(tmp_path / "b")
    (root / "speed.csv").write_text(f"t_ns,speed_mps,distance_m\n1000,0.5,0.0\n2000,{value},0.01\n")
    with pytest.raises(BundleError, match=r"speed.csv:3"):
        BundleReader(root).speed()


def test_nan_in_camera_yaml_is_refused(tmp_path):
    root = make_minimal(tmp_path / "b")
    d = CameraModel.default(80, 60).to_dict()
    d["K"][0][2] = float("nan")
    import yaml
    (root / "camera.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(BundleError, match="finite"):
        CameraModel.load(BundleReader(root).camera_yaml)


def test_reversed_frame_timestamps_are_refused(tmp_path):
    root = make_minimal(tmp_path / "b")
    rows = (root / "frames.csv").read_text().splitlines()
    (root / "frames.csv").write_text("\n".join([rows[0], *reversed(rows[1:])]) + "\n")
    with pytest.raises(BundleError, match=r"frames.csv:3: t_ns .* does not increase"):
        BundleReader(root).frames()


@pytest.mark.parametrize("file", ["../outside.jpg", "/etc/passwd", "frames/../../x.jpg", "frames//0.jpg"])
def test_a_frame_file_outside_the_bundle_is_refused(tmp_path, file):
    root = make_minimal(tmp_path / "b")
    (root / "frames.csv").write_text(f"index,t_ns,file\n0,1000,{file}\n")
    with pytest.raises(BundleError, match="inside the bundle"):
        BundleReader(root).frames()


def test_a_frame_reached_through_a_link_is_not_read(tmp_path):
    root = make_minimal(tmp_path / "b")
    secret = _secret(tmp_path)
    (root / "frames" / "000000.jpg").unlink()
    (root / "frames" / "000000.jpg").symlink_to(secret)
    rd = BundleReader(root)
    with pytest.raises(BundleError, match="symbolic link"):
        rd.read_image(rd.frames()[0])


def test_camera_model_of_another_size_than_the_frames_fails_check(tmp_path):
    root = make_minimal(tmp_path / "b")
    CameraModel.default(640, 480).save(root / "camera.yaml")
    write_manifest(root, {"vehicle": "x"})
    problems = check_bundle(root)
    assert any("640x480" in p and "80x60" in p for p in problems)


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_rover_stitch_with_nan_or_inf_speed_is_a_clear_error(tmp_path, value):
    import subprocess
    import sys
    from test_upload_harness import REPO
    root = make_minimal(tmp_path / "b")
    (root / "speed.csv").write_text(f"t_ns,speed_mps,distance_m\n1000,0.5,0.0\n2000,{value},0.01\n")
    r = subprocess.run([sys.executable, "-c", "import sys; from rover.cli import main; sys.exit(main())",
                        "stitch", str(root)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "speed.csv:3" in r.stderr and "Traceback" not in r.stderr


def test_nan_in_pose_csv_fails_check(tmp_path):
    root = make_minimal(tmp_path / "b")
    (root / "pose.csv").write_text("t_ns,x_m,y_m,heading_rad,cam_tilt_deg\n1000,0.0,0.0,nan,30.0\n")
    write_manifest(root, {"vehicle": "x"})
    assert any("pose.csv:2" in p for p in check_bundle(root))


def test_a_fifo_listed_in_the_manifest_does_not_hang_the_uploader(tmp_path):
    root = make_minimal(tmp_path / "20261214T060000Z_rover01")
    os.mkfifo(root / "frames" / "pipe.jpg")
    files = {f"frames/{i:06d}.jpg": 0 for i in range(3)}
    _manifest_listing(root, ["frames.csv", "speed.csv", "camera.yaml", *files])
    man = json.loads((root / "manifest.json").read_text())
    man["files"]["frames/pipe.jpg"] = {"sha256": "0" * 64, "bytes": 0}
    (root / "manifest.json").write_text(json.dumps(man))
    up = BundleUploader(root, "http://127.0.0.1:9/", "tok-rover01-0123456789abcdef", max_failures=1)
    with pytest.raises(BundleError, match="not a regular file"):
        up.upload()
