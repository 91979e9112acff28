"""The stitching pipeline on simulated runs: continuity, accuracy, robustness, bad input, CLI.

Bundles come from the simulator (drivers.sim.offline.render_bundle) with its ground truth.
"""
import csv
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from rover.cli import main as rover_main
from core.config import RoverConfig
from core.errors import BundleError
from vision.cli import stitch_bundle
from vision.strip_store import StripStore

DIST_M = 1.2


@pytest.fixture(scope="module")
def sim_bundle(tmp_path_factory):
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = DIST_M + 4
    return Path(render_bundle(cfg, tmp_path_factory.mktemp("sim"), DIST_M, 0.5))


@pytest.fixture
def bundle(sim_bundle, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(sim_bundle, dst, ignore=shutil.ignore_patterns("strip", ".strip*"))
    return dst


def truth_xy(bundle: Path) -> dict[int, tuple[float, float]]:
    """True ground point below the camera per frame t_ns (from the simulator's sim/frames.csv)."""
    with (bundle / "sim" / "frames.csv").open() as fh:
        return {int(r["t_ns"]): (float(r["x_m"]), float(r["y_m"])) for r in csv.DictReader(fh)}


def placements(bundle: Path) -> list[dict]:
    with (bundle / "strip" / "placements.csv").open() as fh:
        return list(csv.DictReader(fh))


def flagged(bundle: Path) -> list[dict]:
    return [r for r in placements(bundle) if r["fallback"] == "1" or r["h00"] == ""]


def central_gap_columns(bundle: Path, margin: int = 8) -> int:
    s = StripStore.open(bundle)
    u0, v0, u1, v1 = s.extent
    _, valid = s.read_region(u0 + margin, v0, u1 - margin, v1)
    c = valid.shape[0] // 2
    return int((~valid[c - 200:c + 200].all(axis=0)).sum())


def frame_file(bundle: Path, k: int) -> Path:
    with (bundle / "frames.csv").open() as fh:
        return bundle / list(csv.DictReader(fh))[k]["file"]


def edit_frame(bundle: Path, k: int, fn) -> None:
    p = frame_file(bundle, k)
    cv2.imwrite(str(p), fn(cv2.imread(str(p))))


def rewrite_frames_csv(bundle: Path, fn) -> None:
    lines = (bundle / "frames.csv").read_text().splitlines()
    (bundle / "frames.csv").write_text("\n".join(fn(lines)) + "\n")


# ---- the normal case ---------------------------------------------------------------
def test_continuous_strip_and_trajectory_near_truth(bundle):
    counts = stitch_bundle(bundle)
    assert counts["placed"] == counts["frames"] and counts["fallback"] == 0 and counts["skipped"] == 0
    assert central_gap_columns(bundle) == 0
    truth = truth_xy(bundle)
    with (bundle / "strip" / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["index", "t_ns", "x_m", "y_m"] and len(rows) == counts["frames"]
    err = [np.hypot(float(r["x_m"]) - truth[int(r["t_ns"])][0], float(r["y_m"]) - truth[int(r["t_ns"])][1])
           for r in rows]
    assert max(err) < 0.01                               # 1 cm over 1.2 m
    meta = json.loads((bundle / "strip" / "strip.json").read_text())
    assert meta["mm_per_px"] == 1.0 and meta["to_run"]["knots_scale"][0] == pytest.approx(1.0, abs=0.01)
    s = StripStore.open(bundle)
    # a ground point read back through the mapping lands on its strip pixel
    xy = np.array([[0.8, 0.1]])
    assert np.allclose(s.pixel_to_run(s.run_to_pixel(xy)), xy)


def test_ground_point_localised_from_strip(bundle):
    """A strip pixel maps to the run-frame ground point the simulator rendered there."""
    stitch_bundle(bundle)
    from drivers.sim.truth import load_truth
    truth = load_truth(bundle / "sim")
    s = StripStore.open(bundle)
    x0, x1 = 0.6, 1.2
    tex, _ = truth.texture(x0, x1)
    # compare strip against the true texture at a few run-frame points by local template search
    errs = []
    for x, y in [(0.7, 0.15), (0.9, -0.2), (1.1, 0.0)]:
        u, v = s.run_to_pixel(np.array([[x, y]]))[0].round().astype(int)
        patch, valid = s.read_region(u - 30, v - 30, u + 31, v + 31)
        assert valid.all()
        tu, tv = truth.ground_to_texture_px(np.array([[x, y]]), x0)[0].round().astype(int)
        search = tex[tv - 60:tv + 61, tu - 60:tu + 61]
        res = cv2.matchTemplate(cv2.cvtColor(search, cv2.COLOR_BGR2GRAY), cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY),
                                cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(res)
        errs.append(np.hypot(loc[0] - 30, loc[1] - 30) * truth.r_m * 1000)
        assert score > 0.5
    assert max(errs) < 20                                # mm: well under the 2 cm target


# ---- robustness: a flagged seam, a continuous strip, no exception ------------------------
def _shadow(im):
    h, w = im.shape[:2]
    m = np.ones((h, w), np.float32)
    m[:, : w // 2] = 0.45
    return (im * cv2.GaussianBlur(m, (0, 0), 15)[..., None]).astype(np.uint8)


def _occluder(im):
    im = im.copy()
    cv2.rectangle(im, (300, 150), (520, 420), (30, 40, 200), -1)
    return im


@pytest.mark.parametrize("case,fn,reason", [
    ("blank", lambda im: np.full_like(im, 128), "blank"),
    ("over-exposed", lambda im: np.full_like(im, 255), "blank"),
    ("motion blur", lambda im: cv2.blur(im, (1, 41)), "motion blur"),
    ("passing shadow", _shadow, "photometric step"),
    ("moving occluder", _occluder, "photometric step"),
])
def test_bad_frame_gives_flagged_seam_and_continuous_strip(bundle, case, fn, reason):
    edit_frame(bundle, 12, fn)
    counts = stitch_bundle(bundle)
    f = flagged(bundle)
    assert f and f[0]["index"] == placements(bundle)[12]["index"] and reason in f[0]["reason"], (case, f)
    assert counts["placed"] == counts["frames"]
    assert central_gap_columns(bundle) == 0, case


def test_dropped_frame_bridged(bundle):
    rewrite_frames_csv(bundle, lambda lines: lines[:13] + lines[14:])
    counts = stitch_bundle(bundle)
    assert counts["fallback"] == 0 and central_gap_columns(bundle) == 0
    assert "gap of 1 frame" in placements(bundle)[12]["reason"]


def test_out_of_order_timestamp_skipped_and_flagged(bundle):
    def swap(lines):
        a = lines[13].split(",")
        a[1] = str(int(a[1]) - 300_000_000)
        lines[13] = ",".join(a)
        return lines
    rewrite_frames_csv(bundle, swap)
    counts = stitch_bundle(bundle)
    assert counts["skipped"] == 1 and "out of order" in flagged(bundle)[0]["reason"]
    assert central_gap_columns(bundle) == 0


# ---- bad input ----------------------------------------------------------------------
def test_missing_and_unreadable_frame_files_skipped_and_named(bundle):
    frame_file(bundle, 10).unlink()
    frame_file(bundle, 14).write_bytes(b"\xff\xd8 not a jpeg")
    counts = stitch_bundle(bundle)
    f = flagged(bundle)
    assert counts["skipped"] == 2 and central_gap_columns(bundle) == 0
    assert "missing frame file" in f[0]["reason"] and frame_file(bundle, 10).name in f[0]["reason"]
    assert "unreadable image" in f[1]["reason"] and frame_file(bundle, 14).name in f[1]["reason"]


def test_missing_camera_yaml_names_it_and_keeps_old_strip(bundle):
    stitch_bundle(bundle)
    before = (bundle / "strip" / "strip.json").read_text()
    (bundle / "camera.yaml").unlink()
    with pytest.raises(BundleError, match="camera.yaml"):
        stitch_bundle(bundle)
    assert (bundle / "strip" / "strip.json").read_text() == before


def test_inconsistent_camera_yaml_names_it(bundle):
    text = (bundle / "camera.yaml").read_text().replace("width: 800", "width: 640")
    (bundle / "camera.yaml").write_text(text)
    with pytest.raises(BundleError, match="camera.yaml"):
        stitch_bundle(bundle)
    assert not (bundle / "strip").exists()


def test_cli_stitch_and_mosaic(bundle, tmp_path, capsys):
    assert rover_main(["stitch", str(bundle), "--quiet"]) == 0
    said = capsys.readouterr().out
    # the closing paragraph: frames used, the strip's extent on the ground, the seams to check
    assert re.search(r"frames placed in [\d.]+ s; the strip covers [\d.]+ m of chainage, [\d.]+ m across", said)
    out = tmp_path / "strip.png"
    assert rover_main(["mosaic", str(bundle), "--out", str(out), "--scale", "0.25"]) == 0
    img = cv2.imread(str(out))
    s = StripStore.open(bundle)
    u0, v0, u1, v1 = s.extent
    assert img.shape[1] == pytest.approx((u1 - u0) * 0.25, abs=1) and img.std() > 5
    assert rover_main(["mosaic", str(tmp_path), "--out", str(out)]) == 1
    assert "strip.json: missing" in capsys.readouterr().err


def test_many_frames_lost_upstream_still_registered(bundle):
    """The daemon's vision queue may drop several frames in a row: no flagged seam, no gap."""
    rewrite_frames_csv(bundle, lambda lines: lines[:12] + lines[17:])     # 5 frames (0.25 m) missing
    counts = stitch_bundle(bundle)
    assert counts["fallback"] == 0, [r["reason"] for r in flagged(bundle)]
    assert central_gap_columns(bundle) == 0


def test_restitching_a_closed_bundle_keeps_its_manifest_sound(bundle):
    from core.bundle import write_manifest
    from rover.bundle_check import check_bundle
    stitch_bundle(bundle)
    write_manifest(bundle, {"vehicle": "rover01"})
    assert check_bundle(bundle) == []
    stitch_bundle(bundle)                                  # new strip: its entries are replaced
    assert check_bundle(bundle) == []
    with frame_file(bundle, 3).open("ab") as fh:           # damage elsewhere is not hidden
        fh.write(b"x")
    stitch_bundle(bundle)
    problems = check_bundle(bundle)
    assert len(problems) == 1 and frame_file(bundle, 3).name in problems[0]
