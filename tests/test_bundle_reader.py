"""Reading bundles: minimal bundles from other programs, torn lines, manifest checks."""
import json

import cv2
import numpy as np
import pytest

from core.bundle import BundleReader, write_manifest
from rover.bundle_check import check_bundle
from core.errors import BundleError
from vision.camera_model import CameraModel


def make_minimal(root, n=3):
    (root / "frames").mkdir(parents=True)
    rows = ["index,t_ns,file"]
    for i in range(n):
        img = np.full((60, 80, 3), 40 * i, np.uint8)
        cv2.imwrite(str(root / "frames" / f"{i:06d}.jpg"), img)
        rows.append(f"{i},{1000 + i * 100_000_000},frames/{i:06d}.jpg")
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    (root / "speed.csv").write_text("t_ns,speed_mps,distance_m\n1000,0.5,0.0\n2000,0.5,0.01\n")
    CameraModel.default(80, 60).save(root / "camera.yaml")
    return root


def test_minimal_bundle_reads(tmp_path):
    rd = BundleReader(make_minimal(tmp_path / "b"))
    frames = rd.frames()
    assert [f.index for f in frames] == [0, 1, 2]
    assert rd.read_image(frames[1]).shape == (60, 80, 3)
    assert rd.speed()["distance_m"][-1] == pytest.approx(0.01)
    assert rd.pose() is None and rd.events() == [] and rd.manifest() is None
    assert CameraModel.load(rd.camera_yaml).width == 80


def test_torn_last_line_is_skipped_but_a_bad_middle_line_is_an_error(tmp_path):
    root = make_minimal(tmp_path / "b")
    with (root / "frames.csv").open("a") as fh:
        fh.write("3,12")                      # killed mid-line
    assert len(BundleReader(root).frames()) == 3
    text = (root / "frames.csv").read_text().splitlines()
    text.insert(2, "x,y,z")
    (root / "frames.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(BundleError, match=r"frames.csv:3"):
        BundleReader(root).frames()


def test_missing_pieces_are_named(tmp_path):
    root = make_minimal(tmp_path / "b")
    (root / "camera.yaml").unlink()
    with pytest.raises(BundleError, match="camera.yaml"):
        BundleReader(root)
    root2 = make_minimal(tmp_path / "c")
    (root2 / "frames" / "000001.jpg").write_bytes(b"not a jpeg")
    rd = BundleReader(root2)
    with pytest.raises(BundleError, match="000001.jpg: unreadable"):
        rd.read_image(rd.frames()[1])
    (root2 / "frames" / "000002.jpg").unlink()
    with pytest.raises(BundleError, match="000002.jpg"):
        rd.read_image(rd.frames()[2])


def test_manifest_detects_changes(tmp_path):
    root = make_minimal(tmp_path / "b")
    assert any("manifest.json: missing" in p for p in check_bundle(root))
    man = write_manifest(root, {"vehicle": "t"})
    assert "frames/000000.jpg" in man["files"] and "manifest.json" not in man["files"]
    assert check_bundle(root) == []
    (root / "speed.csv").write_text((root / "speed.csv").read_text() + "3000,0.5,0.02\n")
    (root / "extra.txt").write_text("x")
    probs = check_bundle(root)
    assert any("speed.csv: sha256 differs" in p for p in probs)
    assert any("extra.txt: not in manifest" in p for p in probs)
    (root / "frames" / ".000009.jpg.tmp").write_bytes(b"partial")
    assert any("temporary file" in p for p in check_bundle(root))
    assert json.loads((root / "manifest.json").read_text())["format"] == "rover-bundle"
