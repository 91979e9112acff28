"""The on-board detector thread fed with strip stretches built from real photos."""
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from vision.detector_calibration import load_decode_settings
import pytest

from core.config import DetectConfig
from core.errors import ModelError, VisionError
from vision.crack_measure import crack_length_px
from vision.detect_worker import DETECTIONS_FILE, DetectWorker, rle_decode, rle_encode
from vision.mask_codec import probability_decode, probability_encode
from vision.types import StripStretch

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).parent / "data" / "cfd"
MODEL = ROOT / "vision" / "models" / "crack-yolov8n-seg.onnx"
MM_PER_PX = 1.0
# the shipped model with its decode settings, at the on-board default (calibrated) floor of 0.3
CFG = dict(model=MODEL)


def pixel_to_run(uv: np.ndarray) -> np.ndarray:
    """Strip columns run forward, rows run to the right (y is to the left)."""
    uv = np.asarray(uv, float)
    return np.stack([uv[:, 0] * MM_PER_PX / 1000, (160 - uv[:, 1]) * MM_PER_PX / 1000], axis=1)


def stretch(index: int, image: np.ndarray, u0: int, v0: int = 0) -> StripStretch:
    return StripStretch(index=index, u0=u0, v0=v0, image=image, valid=np.ones(image.shape[:2], bool),
                        mm_per_px=MM_PER_PX, pixel_to_run=pixel_to_run, t_ns=1_000_000 * (index + 1))


class Recorder:
    def __init__(self):
        self.events, self.messages = [], []
        self.lock = threading.Lock()

    def log_event(self, ev: dict) -> None:
        with self.lock:
            self.events.append(ev)

    def notify(self, msg: str) -> None:
        with self.lock:
            self.messages.append(msg)


def _read_lines(bundle: Path) -> list[dict]:
    return [json.loads(line) for line in (bundle / DETECTIONS_FILE).read_text().splitlines()]


def test_detections_are_written_with_strip_geometry(tmp_path):
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    with DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify) as worker:
        worker.on_stretch(stretch(0, img, u0=1000, v0=0))
    lines = _read_lines(tmp_path)
    assert lines, "no crack detected on a cracked validation photo"
    truth = cv2.imread(str(DATA / "masks" / "013.jpg".replace("jpg", "png")), 0) > 0
    for d in lines:
        x0, y0, x1, y1 = d["bbox_px"]
        assert 1000 <= x0 < x1 <= 1480 and 0 <= y0 < y1 <= 320        # strip pixels, offset by u0
        mask = rle_decode(d["mask"]["counts"], tuple(d["mask"]["size"]))
        assert mask.shape == (y1 - y0, x1 - x0) and mask.sum() == d["area_px"]
        ys, xs = np.nonzero(mask)
        assert d["chainage_m"] == pytest.approx((xs.mean() + x0) / 1000, abs=1e-3)
        assert d["lateral_m"] == pytest.approx((160 - ys.mean() - y0) / 1000, abs=1e-3)
        # the shared length definition on the recorded mask (1 mm per strip pixel here)
        assert d["length_m"] == pytest.approx(crack_length_px(mask) / 1000, abs=1e-4)
        assert 0.3 <= d["confidence"] <= 1 and d["speck"] == (d["length_m"] < 0.08 and d["confidence"] < 0.6)
        # the model's mask probability travels with the mask, for the offline refinement
        prob = probability_decode(d["probability"], mask.shape)
        t = load_decode_settings(MODEL).mask_threshold       # 8-bit storage: within 1/255
        assert (prob[mask] >= t - 0.01).all() and prob.max() <= 1 and (prob[~mask] < t + 0.01).all()
    # the operator is told once per crack, with an event
    ids = {d["crack_id"] for d in lines}
    assert len(rec.messages) == len(ids)
    assert sum(e["event"] == "detection" for e in rec.events) == len(ids)
    assert rec.events[-1]["message"] == "detector closed" and rec.events[-1]["stretches"] == 1


def test_crack_continuing_into_next_stretch_keeps_its_id(tmp_path):
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    with DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify) as worker:
        worker.on_stretch(stretch(0, np.ascontiguousarray(img[:, :240]), u0=0))
        worker.on_stretch(stretch(1, np.ascontiguousarray(img[:, 240:]), u0=240))
    lines = _read_lines(tmp_path)
    first = {d["crack_id"] for d in lines if d["stretch"] == 0}
    second = {d["crack_id"] for d in lines if d["stretch"] == 1}
    assert first and second and first & second         # a crack crossing column 240 is one crack
    assert len(rec.messages) == len(first | second)


def test_on_stretch_never_blocks_and_drops_are_logged(tmp_path):
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "025.jpg"))
    big = np.hstack([img] * 4)
    worker = DetectWorker(DetectConfig(**CFG, queue_size=1), tmp_path, rec.log_event, rec.notify)
    try:
        t0 = time.perf_counter()
        for i in range(12):
            worker.on_stretch(stretch(i, big, u0=1920 * i))
        handed_s = time.perf_counter() - t0
    finally:
        worker.close()
    assert handed_s < 0.5 * worker.counts["busy_s"]      # the caller did not wait for the model
    dropped = [e for e in rec.events if e["event"] == "dropped"]
    assert worker.counts["dropped"] == len(dropped) >= 1
    assert worker.counts["stretches"] + worker.counts["dropped"] == 12


def test_missing_or_bad_model_fails_at_start_up(tmp_path):
    rec = Recorder()
    with pytest.raises(ModelError):
        DetectWorker(DetectConfig(model=tmp_path / "missing.onnx"), tmp_path, rec.log_event, rec.notify)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(ModelError):
        DetectWorker(DetectConfig(model=bad), tmp_path, rec.log_event, rec.notify)
    with pytest.raises(ModelError):
        DetectWorker(DetectConfig(model=Path(__file__).parent / "data" / "models" / "identity-not-yolo.onnx"),
                     tmp_path, rec.log_event, rec.notify)
    assert not (tmp_path / DETECTIONS_FILE).exists() and rec.messages == []


def test_close_is_idempotent_and_later_stretches_are_ignored(tmp_path):
    rec = Recorder()
    worker = DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify)
    worker.close()
    worker.close()
    worker.on_stretch(stretch(0, cv2.imread(str(DATA / "images" / "013.jpg")), u0=0))
    assert worker.counts["stretches"] == 0 and (tmp_path / DETECTIONS_FILE).read_text() == ""


def test_rle_and_length_helpers():
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = rng.random((rng.integers(1, 9), rng.integers(1, 9))) > 0.5
        assert (rle_decode(rle_encode(m), m.shape) == m).all()
    assert rle_encode(np.array([[True, True], [False, True]])) == [0, 2, 1, 1]
    with pytest.raises(ValueError, match="covers"):
        rle_decode([1, 2], (2, 2))
    p = rng.random((7, 11)).astype(np.float32)
    back = probability_decode(probability_encode(p), p.shape)
    hi = p >= 0.5
    assert np.abs(back[hi] - p[hi]).max() <= 0.5 / 255 + 1e-6 and (back[~hi] == 0).all()
    for bad in ({"format": "png-u8", "data": "@@@"}, {"format": "raw"}, probability_encode(p[:3])):
        with pytest.raises(ValueError):
            probability_decode(bad, p.shape)
    # lengths: the shared definition (vision.crack_measure), see tests/test_crack_measure.py
    diag = np.eye(50, dtype=bool)
    assert crack_length_px(diag) == pytest.approx(50 * np.sqrt(2), rel=0.03)
    bar = np.zeros((20, 100), bool)
    bar[9:12, 10:90] = True
    assert crack_length_px(bar) == pytest.approx(80, rel=0.03)


def test_a_detector_failure_reaches_the_caller_instead_of_being_swallowed(tmp_path):
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    worker = DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify)

    def broken(*_a, **_k):                      # e.g. onnxruntime failing mid-run
        raise RuntimeError("inference session lost")

    worker.detector.detect = broken
    worker.on_stretch(stretch(0, img, u0=0))
    deadline = time.monotonic() + 10
    while worker.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(VisionError, match="inference session lost"):
        worker.on_stretch(stretch(1, img, u0=480))
    worker.close()                              # raised once already: close() cleans up quietly
    assert any(e.get("event") == "fault" for e in rec.events)


def test_a_failure_on_the_last_stretch_is_raised_at_close(tmp_path):
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    worker = DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify)
    worker.detector.detect = lambda *_a, **_k: (_ for _ in ()).throw(RuntimeError("boom"))
    worker.on_stretch(stretch(0, img, u0=0))
    with pytest.raises(VisionError, match="boom"):
        worker.close()


def test_rle_decode_refuses_hostile_counts():
    with pytest.raises(ValueError, match="covers"):
        rle_decode([10 ** 13], (4, 4))                  # refused before allocating anything
    with pytest.raises(ValueError, match="integers"):
        rle_decode([1.9, 3.2], (1, 5))
    with pytest.raises(ValueError, match="integers"):
        rle_decode([-1, 17], (4, 4))


def test_no_data_edge_is_not_reported_as_a_crack(tmp_path):
    """A stretch whose frames left a slanted black no-data wedge: the detector sees the black
    edge as a crack (56 px of it on this photo before vision.no_data); nothing is kept near it."""
    rec = Recorder()
    img = cv2.imread(str(DATA / "images" / "013.jpg"))
    truth = cv2.imread(str(DATA / "masks" / "013.png"), 0) > 0
    h, w = img.shape[:2]
    wedge = np.zeros((h, w), np.uint8)
    cv2.fillPoly(wedge, [np.array([[0, 0], [w, 0], [w, 40], [0, 90]], np.int32)], 1)
    valid = wedge == 0
    img[~valid] = 0
    st = StripStretch(index=0, u0=0, v0=0, image=img, valid=valid, mm_per_px=MM_PER_PX,
                      pixel_to_run=pixel_to_run, t_ns=1)
    with DetectWorker(DetectConfig(**CFG), tmp_path, rec.log_event, rec.notify) as worker:
        worker.on_stretch(st)
    found = np.zeros((h, w), bool)
    for d in _read_lines(tmp_path):
        x0, y0, x1, y1 = d["bbox_px"]
        found[y0:y1, x0:x1] |= rle_decode(d["mask"]["counts"], tuple(d["mask"]["size"]))
    near_edge = cv2.dilate((~valid).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0   # 4 px
    assert not (found & near_edge).any()
    assert (found & truth & valid).sum() > 0.3 * (truth & valid).sum()     # the crack is still found
