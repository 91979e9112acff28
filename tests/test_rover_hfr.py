"""rover-hfr end to end on small synthetic bundles whose strip is written through StripStore."""
import json
import math

import cv2
import numpy as np
import pytest

from core.errors import BundleError, ModelError, RoverError
from tools import hfr as H
from vision.backend.pipeline import HfrOptions, run_hfr
from vision import metrics as M
from vision.strip_store import StripStore

from hfr_synth import coarse_seed, make_bundle

OPTS = HfrOptions(progress=False)


def _load(b):
    out = b / "hfr"
    return json.loads((out / "cracks.geojson").read_text()), json.loads((out / "metrics.json").read_text())


def test_crack_crossing_tiles_stays_one_crack_and_is_measured(tmp_path):
    b, truth = make_bundle(tmp_path / "run", length_px=900, tile_px=256)
    res = run_hfr(b, OPTS, say=lambda m: None)
    geo, met = _load(b)
    cracks = [f for f in geo["features"] if f["properties"]["kind"] == "crack"]
    assert len(cracks) == 1 and met["run"]["count"] == 1          # 4 tiles long, one crack
    t = M.measure_crack(truth)
    p = cracks[0]["properties"]
    assert p["length_m"] == pytest.approx(t.length_px / 1000, rel=0.05)
    # width = the crack's extent across its centreline (truth: its area over its length; a thick cv2
    # polyline is wider than 3 px on its slanted parts), read from the image's cross-profile
    # (the distance-map width of the mask gave 3.9 here, 18 % short)
    assert p["mean_width_mm"] == pytest.approx(truth.sum() / t.length_px, rel=0.1)
    assert p["chainage_start_m"] == pytest.approx(0.01, abs=0.01)
    assert p["chainage_end_m"] == pytest.approx(0.89, abs=0.01)
    assert p["confidence"] == pytest.approx(0.8, abs=0.05)
    assert {"id", "branches", "max_width_mm", "centreline"} <= set(p)
    # geometry in the run frame: the crack lies right of the path (y < 0), ~0.15 m
    xy = np.array([pt for poly in cracks[0]["geometry"]["coordinates"] for ring in poly for pt in ring])
    assert cracks[0]["geometry"]["type"] == "MultiPolygon"
    assert xy[:, 0].min() >= 0 and xy[:, 0].max() <= 0.9
    assert -0.2 < xy[:, 1].mean() < -0.1
    line = [f for f in geo["features"] if f["properties"]["kind"] == "centreline"]
    assert len(line) == 1 and line[0]["geometry"]["type"] == "LineString"
    assert {"count", "total_length_m", "mean_width_mm", "sci", "continuity_m", "branches"} <= set(met["run"])
    assert met["run"]["sci"] == pytest.approx(1.0)


@pytest.mark.parametrize("gap_px, join_mm, cracks", [((420, 460), None, 1),    # 40 mm: one crack by default
                                                      ((420, 460), 0.0, 2),     # the crack rule (25 mm) alone
                                                      ((400, 470), None, 2)])   # 70 mm: beyond the join
def test_a_crack_lost_for_a_few_centimetres_counts_once(tmp_path, gap_px, join_mm, cracks):
    b, _ = make_bundle(tmp_path / "run", length_px=900, tile_px=256, gap_px=gap_px)
    opts = OPTS if join_mm is None else HfrOptions(progress=False, join_gap_mm=join_mm)
    res = run_hfr(b, opts, say=lambda m: None)
    _, met = _load(b)
    assert met["run"]["count"] == cracks
    assert sum(c.length_px for c in res.cracks) == pytest.approx(900 - (gap_px[1] - gap_px[0]), rel=0.08)


def test_reads_the_on_board_workers_rle_records(tmp_path):
    b, truth = make_bundle(tmp_path / "run", length_px=600, rle=True)
    assert '"format": "rle"' in (b / "detections.jsonl").read_text()
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert len(res.cracks) == 1 and not any("unreadable line" in n for n in res.notes)
    assert res.cracks[0].length_px == pytest.approx(M.measure_crack(truth).length_px, rel=0.05)


def test_mask_tiles_align_with_strip_tiles(tmp_path):
    b, truth = make_bundle(tmp_path / "run", length_px=600, tile_px=256)
    run_hfr(b, OPTS, say=lambda m: None)
    store = StripStore.open(b)
    names = sorted(p.name for p in (b / "strip" / "tiles").glob("*.png"))
    assert names == sorted(p.name for p in (b / "hfr" / "tiles").glob("*.png"))
    full = np.zeros((512, 768), bool)
    for tu, tv in store.tile_keys:
        m = cv2.imread(str(b / "hfr" / "tiles" / f"u{tu:+05d}_v{tv:+05d}.png"), cv2.IMREAD_GRAYSCALE)
        assert m.shape == (256, 256) and set(np.unique(m)) <= {0, 255}
        full[tv * 256:(tv + 1) * 256, tu * 256:(tu + 1) * 256] = m > 0
    s = M.pixel_scores(full[:300, :600], truth, tol_px=2)
    assert s["f1"] > 0.9                                          # the mosaic of mask tiles is the crack


def test_refinement_beats_the_coarse_detections(tmp_path):
    b, truth = make_bundle(tmp_path / "run", length_px=600)
    for variant in ("yolo", "yolo+hfr"):
        run_hfr(b, HfrOptions(variant=variant, progress=False), say=lambda m: None)
        full = np.zeros((512, 768), bool)
        for p in (b / "hfr" / "tiles").glob("*.png"):
            tu, tv = int(p.stem[1:6]), int(p.stem[8:13])
            full[tv * 256:(tv + 1) * 256, tu * 256:(tu + 1) * 256] = cv2.imread(str(p), 0) > 0
        f1 = M.pixel_scores(full[:300, :600], truth)["f1"]
        if variant == "yolo":
            f1_yolo = f1
    assert f1 > f1_yolo + 0.2


def test_empty_road_is_a_valid_empty_result(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=400, crack=False)
    res = run_hfr(b, OPTS, say=lambda m: None)
    geo, met = _load(b)
    assert res.cracks == [] and geo["features"] == [] and met["run"]["count"] == 0
    assert met["run"]["total_length_m"] == 0 and "No cracks found" in (b / "hfr" / "report.html").read_text()


def test_no_detections_file_detects_afresh(tmp_path):
    b, truth = make_bundle(tmp_path / "run", length_px=500, detections=False)
    called = []

    def detector(name):
        called.append(name)
        return lambda bgr: (cv2.GaussianBlur(bgr[..., 0], (0, 0), 3) < 135).astype(np.uint8) * 255

    msgs = []
    res = run_hfr(b, OPTS, say=msgs.append, detector=detector)
    assert called == ["yolo"]
    assert any("detections.jsonl: missing" in n for n in res.notes)
    assert len(res.cracks) == 1
    assert "afresh" in json.loads((b / "hfr" / "metrics.json").read_text())["seeds"]


def test_no_detections_and_no_model_gives_empty_result_and_says_why(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=300, detections=False)

    def detector(name):
        raise ModelError("models/crack-yolov8n-seg.onnx: missing")

    msgs = []
    res = run_hfr(b, OPTS, say=msgs.append, detector=detector)
    assert res.cracks == [] and any("no yolo detector" in m for m in msgs)
    _, met = _load(b)
    assert met["run"]["count"] == 0 and any("no seeds" in n for n in met["notes"])


def test_empty_detections_file_and_torn_lines(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=500)
    text = (b / "detections.jsonl").read_text()
    (b / "detections.jsonl").write_text("not json\n" + text + '{"bbox": [1, 2')     # garbage + torn tail
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert len(res.cracks) == 1 and any("2 unreadable line(s)" in n for n in res.notes)
    (b / "detections.jsonl").write_text("")
    res = run_hfr(b, OPTS, say=lambda m: None, detector=lambda n: (lambda bgr: np.zeros(bgr.shape[:2], np.uint8)))
    assert any("no detections in the file" in n for n in res.notes) and res.cracks == []


def test_bundle_without_strip_or_frames_gives_clear_message_and_empty_result(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    import shutil
    shutil.rmtree(b / "strip")
    msgs = []
    # stitching what cannot be stitched is a failed run (issue 16), not an empty result
    with pytest.raises(RoverError, match="stitching failed"):
        run_hfr(b, OPTS, say=msgs.append)
    assert any("no strip map yet; running `rover stitch" in m for m in msgs)
    res = run_hfr(b, HfrOptions(stitch_if_missing=False, progress=False), say=msgs.append)
    assert any("strip.json: missing (run `rover stitch" in n for n in res.notes)


def test_crashed_bundle_corrupt_strip_and_missing_folder(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    (b / "frames.csv").unlink()                                    # partial: core file gone
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert any("partial bundle" in n for n in res.notes) and len(res.cracks) == 1
    (b / "strip" / "tiles" / "u+0001_v+0000.png").write_bytes(b"torn")   # a tile of a killed writer
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert any("strip tile (1, 0) skipped" in n for n in res.notes)
    assert not (b / "hfr" / "tiles" / "u+0001_v+0000.png").exists() and (b / "hfr" / "tiles" / "u+0000_v+0000.png").exists()
    (b / "strip" / "strip.json").write_text("{broken")
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert res.cracks == [] and any("unreadable strip description" in n for n in res.notes)
    with pytest.raises(BundleError, match="not a bundle folder"):
        run_hfr(tmp_path / "nope", OPTS)
    with pytest.raises(RoverError, match="unknown variant"):
        run_hfr(b, HfrOptions(variant="magic"))


def test_cli_exit_codes(tmp_path, capsys):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    assert H.main([str(b), "--quiet"]) == 0
    assert "1 crack(s)" in capsys.readouterr().out
    assert H.main([str(tmp_path / "missing"), "--quiet"]) == 1
    assert "not a bundle folder" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("morphology:\n  kk: 1\n")
    assert H.main([str(b), "--quiet", "--config", str(bad)]) == 1
    assert "morphology.kk" in capsys.readouterr().err


def test_simulated_bundle_without_strip_is_stitched_first(tmp_path):
    """A real (simulated) minimal bundle: rover-hfr runs the stitcher, says so, finds the crack."""
    from drivers.sim.offline import render_bundle
    from core.config import load_config
    cfg = load_config(None, {"sim": {"road": {"length_m": 3.0}}, "camera": {"fps": 5.0}})
    b = render_bundle(cfg, tmp_path / "20261214T060000Z_sim01", 0.8)
    msgs = []
    res = run_hfr(b, HfrOptions(variant="hfr-only", progress=False), say=msgs.append)
    assert any("running `rover stitch" in m for m in msgs)
    assert (b / "strip" / "strip.json").exists() and res.tiles > 0
    assert len(res.cracks) >= 1                       # the simulator puts a crack in the first metre
    geo, met = _load(b)
    xs = [pt[0] for f in geo["features"] if f["properties"]["kind"] == "crack"
          for poly in f["geometry"]["coordinates"] for ring in poly for pt in ring]
    assert -0.5 < min(xs) and max(xs) < 2.0           # in the run frame, where the drive was


def test_stored_mask_probability_reaches_the_refinement(tmp_path):
    import json
    from vision.hfr.bundle_seeds import DetectionSeeds
    from vision.mask_codec import probability_encode, rle_decode
    b, _ = make_bundle(tmp_path / "run", length_px=500, rle=True)
    lines = [json.loads(x) for x in (b / "detections.jsonl").read_text().splitlines() if x.strip()]
    out = []
    for d in lines:
        m = rle_decode(d["mask"]["counts"], tuple(d["mask"]["size"]))
        d["probability"] = probability_encode(np.where(m, 0.99, 0.6).astype(np.float32))
        out.append(json.dumps(d))
    with_prob = "\n".join(out) + "\n"
    torn = dict(lines[0], probability={"format": "png-u8", "size": [1, 1], "data": "not base64!"})
    (b / "detections.jsonl").write_text(with_prob + json.dumps(torn) + "\n")
    src = DetectionSeeds.load(b / "detections.jsonl")
    # the corrupt probability loses only itself: its mask is kept
    assert len(src) == len(lines) + 1 and src.skipped_lines == 0 and src.bad_probability_lines == 1
    x0, y0, x1, y1 = lines[-1]["bbox_px"]           # away from the torn duplicate of lines[0]
    h, w = y1 - y0 + 20, x1 - x0 + 20
    seed, conf, prob = src(x0 - 10, y0 - 10, np.zeros((h, w, 3), np.uint8), np.ones((h, w), bool))
    assert prob is not None and seed.any()
    assert np.allclose(prob[seed], 0.99, atol=0.005) and (prob[~seed] <= 0.6 + 0.005).all()
    res = run_hfr(b, OPTS, say=lambda m: None)
    assert len(res.cracks) == 1 and any("unreadable mask probability" in n for n in res.notes)
    # rover-hfr refines with it: an erosion that would prune nearly everything keeps what the
    # detector is sure of (p 0.99 >= protect_min) only when the probability reaches refine()
    from vision.hfr.refine import load_hfr_config
    harsh = load_hfr_config()
    harsh.morphology.k1, harsh.morphology.k2 = 0.9, 0.99
    harsh.boundary.band_px = 0          # the erosion's protection alone (the snap re-adds edges)
    def refined_px():
        run_hfr(b, OPTS, harsh, say=lambda m: None)
        return sum(int((cv2.imread(str(p), 0) > 0).sum()) for p in (b / "hfr" / "tiles").glob("*.png"))
    (b / "detections.jsonl").write_text(with_prob)
    guarded = refined_px()
    (b / "detections.jsonl").write_text("\n".join(json.dumps({k: v for k, v in d.items() if k != "probability"})
                                                 for d in lines) + "\n")
    bare = refined_px()
    assert guarded > 2 * bare


def test_nothing_is_reported_along_the_no_data_edge(tmp_path):
    from hfr_synth import crack_truth, road
    from vision.camera_model import CameraModel
    from vision.strip_store import RunMapping
    # a strip whose road ends in no-data 60 px from the top; a crack runs right along that edge
    # and a true one across the middle
    b = tmp_path / "run"
    (b / "frames").mkdir(parents=True)
    (b / "frames.csv").write_text("index,t_ns,file\n")
    (b / "speed.csv").write_text("t_ns,speed_mps,distance_m\n0,0.5,0.0\n")
    CameraModel.default().save(b / "camera.yaml")
    h, w = 300, 600
    truth = crack_truth(h, w, 3, amp_px=10.0)
    along_edge = np.zeros((h, w), bool)
    along_edge[61:63, 20:580] = True
    g = road(h, w, 1)
    g = g - 60 * cv2.GaussianBlur((truth | along_edge).astype(np.float32), (0, 0), 0.6)
    valid = np.ones((h, w), bool)
    valid[:60] = False
    with StripStore.create(b, mm_per_px=1.0, tile_px=256) as store:
        store.set_mapping(RunMapping.uniform(1.0, 1.0, w))
        store.write_region(0, 0, cv2.cvtColor(np.clip(g, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR), valid)
    seeds = lambda name: (lambda bgr: ((cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) < 110) * 255).astype(np.uint8))
    opts = HfrOptions(variant="yolo", progress=False)
    run_hfr(b, opts, say=lambda m: None, detector=seeds)
    store = StripStore.open(b)
    T = store.tile_px
    out = np.zeros((h, w), bool)
    for tu, tv in store.tile_keys:
        m = cv2.imread(str(b / "hfr" / "tiles" / f"u{tu:+05d}_v{tv:+05d}.png"), 0) > 0
        y0, x0 = tv * T, tu * T
        out[y0:min(y0 + T, h), x0:min(x0 + T, w)] |= m[:min(T, h - y0), :min(T, w - x0)]
    assert not out[:64].any()                         # the edge line (within 4 mm) is gone
    assert (out & truth).sum() > 0.5 * truth[64:].sum()   # the real crack is kept
    opts.edge_mm = 0                                  # switched off, the edge line comes back
    run_hfr(b, opts, say=lambda m: None, detector=seeds)
    m = cv2.imread(str(b / "hfr" / "tiles" / "u+0000_v+0000.png"), 0) > 0
    assert m[60:64].any()


def test_short_unsure_cracks_are_listed_but_not_confirmed(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=500)
    res = run_hfr(b, OPTS, say=lambda m: None)
    geo, met = _load(b)
    assert met["run"]["count_confirmed"] == met["run"]["count"] == 1      # one long crack
    assert met["cracks"][0]["confirmed"] is True
    # the same crack, judged a speck: shorter than speck_mm and less sure than speck_confidence
    opts = HfrOptions(**{**OPTS.__dict__, "speck_mm": 10_000.0, "speck_confidence": 1.01})
    run_hfr(b, opts, say=lambda m: None)
    geo, met = _load(b)
    # still listed, but not counted (survey.crack_rule.specks_apart): a speck is no crack under the rule
    assert met["run"]["count"] == 0 and met["run"]["count_confirmed"] == 0 and len(met["cracks"]) == 1
    assert met["run"]["total_length_confirmed_m"] == 0 and met["cracks"][0]["confirmed"] is False
    assert met["cracks"][0]["counted"] is False and "speck" in met["cracks"][0]["apart_reason"]
    page = (b / "hfr" / "report.html").read_text()
    assert "speck?" in page and "10000 mm long" in page


def test_rover_hfr_model_option_detects_afresh_with_that_file(tmp_path, capsys):
    import shutil
    from pathlib import Path
    from vision.detector_calibration import settings_path
    from vision.model_files import resolve_model
    b, _ = make_bundle(tmp_path / "run", length_px=300, detections=False)
    # a model named that does not exist is a clear error, and no hfr/ is written
    assert H.main([str(b), "--quiet", "--model", str(tmp_path / "nope.onnx")]) == 1
    assert "nope.onnx" in capsys.readouterr().err and not (b / "hfr").exists()
    m = tmp_path / "other" / "det.onnx"
    m.parent.mkdir()
    shutil.copy(resolve_model(None), m)
    shutil.copy(settings_path(resolve_model(None)), settings_path(m))
    res = run_hfr(b, HfrOptions(progress=False, model=m), say=lambda s: None)
    assert "det.onnx" in json.loads((res.out_dir / "metrics.json").read_text())["seeds"]


def test_detect_afresh_passes_over_the_onboard_detections(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=500)          # with its detections.jsonl
    called = []

    def detector(name):
        called.append(name)
        return lambda bgr: (cv2.GaussianBlur(bgr[..., 0], (0, 0), 3) < 135).astype(np.uint8) * 255

    res = run_hfr(b, OPTS, say=lambda m: None, detector=detector)
    assert called == [] and "afresh" not in json.loads((b / "hfr" / "metrics.json").read_text())["seeds"]
    res = run_hfr(b, HfrOptions(progress=False, detect_afresh=True), say=lambda m: None, detector=detector)
    assert called == ["yolo"] and len(res.cracks) == 1
    assert any("not used (asked to detect afresh)" in n for n in res.notes)
    assert "afresh" in json.loads((b / "hfr" / "metrics.json").read_text())["seeds"]
