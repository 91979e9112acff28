"""Multi-scale decoding (vision.multiscale): passes mapped back, probabilities averaged, settings checked."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import ModelError, VisionError
from vision.detector_calibration import load_decode_settings, settings_path
from vision.multiscale import check_scales, combine_passes, rescale_instance
from vision.tiling import TiledDetector
from vision.yolo_seg import Instance, YoloSegModel, instances_to_mask

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "vision" / "models" / "crack-yolov8n-seg.onnx"
DATA = Path(__file__).parent / "data" / "cfd"


def _bar(box, prob_in, prob_out=0.1, conf=0.8):
    x0, y0, x1, y1 = box
    p = np.full((y1 - y0, x1 - x0), prob_out, np.float32)
    p[(y1 - y0) // 2 - 1:(y1 - y0) // 2 + 2, :] = prob_in
    return Instance(box, p > 0.5, conf, 0, p)


def test_scales_are_checked():
    assert check_scales([1, 1.333]) == (1.0, 1.333)
    for bad, msg in (([], "at least one"), ([1, 1], "repeat"), ([1, 3.0], "outside"), (["x"], "numbers")):
        with pytest.raises(VisionError, match=msg):
            check_scales(bad)


def test_an_instance_found_upscaled_maps_back_to_the_photo():
    # a 3-px bar at rows 49-51 of a pass at scale 2 is a bar at rows ~24.5-25.5 of the photo
    inst = _bar((40, 0, 240, 100), 0.95)
    back = rescale_instance(inst, 2.0, (60, 200), 0.5)
    assert back.box == (20, 0, 120, 50)
    rows = np.nonzero(back.mask.any(axis=1))[0]
    assert rows.min() >= 23 and rows.max() <= 26
    assert back.probability.shape == back.mask.shape
    # scale 1 keeps the box and re-draws the mask at the threshold asked for
    same = rescale_instance(inst, 1.0, (100, 300), 0.05)
    assert same.box == inst.box and same.mask.all()


def test_passes_average_and_a_crack_only_one_pass_saw_is_dropped():
    both_a = _bar((0, 0, 100, 20), 0.95)
    both_b = _bar((2, 0, 102, 20), 0.85)
    lone = _bar((0, 60, 100, 80), 0.9)              # only the first pass found it
    out = combine_passes([[both_a, lone], [both_b]], threshold=0.75)
    assert len(out) == 1
    (g,) = out
    assert g.box == (0, 0, 102, 20)
    # where both passes give 0.95 and 0.85, the mean 0.9 is kept; where only one does, 0.475 is not
    assert g.probability[10, 50] == pytest.approx(0.9) and g.mask[10, 50]
    assert not g.mask[10, 0] and not g.mask[10, 101]
    # the confidence floor applies to the group
    assert combine_passes([[both_a], [both_b]], 0.75, min_confidence=0.9) == []


def test_a_real_photo_decoded_at_two_scales():
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    with YoloSegModel(MODEL, confidence=0.3) as m:
        single = TiledDetector(m, scales=[1.0])
        one = instances_to_mask(single.detect(img), img.shape[:2]) > 0
        det = TiledDetector(m, scales=[1.0, 1.333])
        assert m.keep_probability            # the passes need it ...
        found = det.detect(img)
        assert found and all(i.probability is None for i in found)   # ... the caller did not ask for it
        two = instances_to_mask(found, img.shape[:2]) > 0
        # the upscaled pass is tiled at the model's size (not letterboxed back down)
        (s1, p1), (s2, p2) = det.pass_seen(img)
        assert s2 == 1.333 and len({x.window for x in p2}) == 2
    # the same cracks: most of either mask lies within 2 px of the other
    near = lambda a, b: (a & (cv2.dilate(b.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)).sum() / a.sum()
    assert near(two, one) > 0.8 and near(one, two) > 0.7


def test_decode_settings_carry_scales_and_refuse_bad_ones(tmp_path):
    p = tmp_path / "m.onnx"
    shutil.copy(MODEL, p)
    shutil.copy(settings_path(MODEL), settings_path(p))
    raw = json.loads(settings_path(p).read_text())
    raw.pop("scales", None)
    settings_path(p).write_text(json.dumps(raw))
    assert load_decode_settings(p).scales == [1.0]           # settings from before scales
    settings_path(p).write_text(json.dumps(raw | {"scales": [1.0, 9.0]}))
    with pytest.raises(ModelError, match=r"m\.decode\.json.*outside"):
        YoloSegModel(p)
    settings_path(p).write_text(json.dumps(raw | {"scales": [1.0, 1.5], "scales_mask_threshold": 1.2}))
    with pytest.raises(ModelError, match="scales_mask_threshold"):
        YoloSegModel(p)
    settings_path(p).write_text(json.dumps(raw | {"scales": [1.0, 1.5], "scales_mask_threshold": 0.7}))
    with YoloSegModel(p) as m:
        fitted = TiledDetector(m)
        assert fitted.scales == (1.0, 1.5) and fitted.scales_mask_threshold == 0.7
        # one pass (the on-board detector) keeps the model's own threshold; other scales do too
        assert TiledDetector(m, scales=[1.0]).scales_mask_threshold == m.mask_threshold
        assert TiledDetector(m, scales=[1.0, 1.25]).scales_mask_threshold == m.mask_threshold


def test_calibrate_detector_fits_scales_into_existing_settings(tmp_path, capsys):
    from tools import calibrate_detector
    p = tmp_path / "m.onnx"
    shutil.copy(MODEL, p)
    shutil.copy(settings_path(MODEL), settings_path(p))
    before = load_decode_settings(p)
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["013", "025"], "val": ["063"]}))
    rc = calibrate_detector.main(["--model", str(p), "--data", str(DATA), "--split", str(split),
                                  "--scales", "1;1,1.333", "--mask-thresholds", "0.7,0.8"])
    assert rc == 0
    s = load_decode_settings(p)
    assert s.scales in ([1.0], [1.0, 1.333]) and s.mask_threshold == before.mask_threshold
    assert s.scales_mask_threshold in ((None,) if s.scales == [1.0] else (0.7, 0.8))
    assert (s.platt_a, s.platt_b, s.photometric) == (before.platt_a, before.platt_b, before.photometric)
    assert s.fitted_on["scales_fit"]["part"] == "train" and s.fitted_on["scales_fit"]["datasets"] == ["cfd"]
    assert "scales [1.0, 1.333] mask threshold 0.80" in capsys.readouterr().out
    # malformed scales are a clear error, and the settings are left as they were
    assert calibrate_detector.main(["--model", str(p), "--data", str(DATA), "--split", str(split),
                                    "--scales", "1;1,abc"]) == 1
    assert "--scales" in capsys.readouterr().err and load_decode_settings(p) == s


def test_the_onboard_worker_runs_one_pass_unless_configured(tmp_path):
    from core.config import DetectConfig
    from vision.detect_worker import DetectWorker
    p = tmp_path / "m.onnx"
    shutil.copy(MODEL, p)
    raw = json.loads(settings_path(MODEL).read_text())
    settings_path(p).write_text(json.dumps(raw | {"scales": [1.0, 1.333], "scales_mask_threshold": 0.75}))
    for multiscale, want in ((False, (1.0,)), (True, (1.0, 1.333))):
        bundle = tmp_path / f"b{multiscale}"
        bundle.mkdir()
        w = DetectWorker(DetectConfig(model=str(p), multiscale=multiscale), bundle, lambda e: None, lambda m: None)
        try:
            assert w.detector.scales == want
        finally:
            w.close()


def test_a_later_pass_skips_tiles_the_first_found_nothing_in_and_the_result_is_the_same():
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    wide = np.full((320, 1500, 3), 128, np.uint8)       # the photo, then plain grey road
    wide[:, :480] = img
    with YoloSegModel(MODEL, confidence=0.3) as m:
        det = TiledDetector(m, scales=[1.0, 1.5], scales_mask_threshold=0.75)
        runs = []
        predict = m.predict
        m.predict = lambda tile, valid=None: runs.append(tile.shape) or predict(tile, valid)
        skipped = det.pass_seen(wide)
        n_skipped, runs[:] = len(runs), []
        full = det.pass_seen(wide, lowest_threshold=0.4)     # 2 x 0.4 < 1: nothing may be skipped
        assert n_skipped < len(runs)
        a = instances_to_mask(det.decode_passes(skipped, wide.shape[:2], 0.75), wide.shape[:2])
        b = instances_to_mask(det.decode_passes(full, wide.shape[:2], 0.75), wide.shape[:2])
    assert a.any() and np.array_equal(a, b)


def test_box_pairs_are_the_overlapping_ones():
    from vision.tiling import box_pairs
    boxes = [(0, 0, 10, 10), (11, 0, 20, 10), (30, 30, 40, 40), (5, 5, 8, 8)]
    assert box_pairs(boxes, 0) == [(0, 3)]
    assert box_pairs(boxes, 2) == [(0, 1), (0, 3), (1, 3)]     # 11 - 2 < 8 + 2
