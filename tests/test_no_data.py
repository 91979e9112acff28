"""vision.no_data: the no-data a detector sees is road mirrored across the edge, not a seam."""
import cv2
import numpy as np

from vision.backend.pipeline import HfrOptions, run_hfr
from vision.camera_model import CameraModel
from vision.no_data import fill_no_data, reflect_no_data
from vision.strip_store import RunMapping, StripStore


def _road(h, w, seed=0):
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.normal(120, 25, (h, w)).astype(np.float32), (0, 0), 1.0)
    return cv2.cvtColor(np.clip(g, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def test_no_data_takes_the_valid_road_mirrored_across_its_edge():
    img = _road(200, 160)
    valid = np.ones((200, 160), bool)
    valid[:50] = False
    out = reflect_no_data(img, valid)
    assert (out[50:] == img[50:]).all()                       # the road itself is untouched
    assert (out[49] == img[51]).all() and (out[10] == img[90]).all()
    # no seam: the filled side is as textured as the road (a flat fill has no texture at all)
    assert out[:50].std() > 0.8 * img[50:].std()
    assert fill_no_data(img, valid)[:50].std() == 0.0
    # deep no-data, whose mirror is no-data too, takes the road colour
    valid[:, :] = False
    valid[150:, :] = True
    deep = reflect_no_data(img, valid)
    assert (deep[150:] == img[150:]).all() and (deep[0] == np.median(img[150:][::4, ::4].reshape(-1, 3), axis=0).astype(np.uint8)).all()
    assert reflect_no_data(img, np.ones((200, 160), bool)) is img


def test_rover_hfr_shows_its_detector_mirrored_road_not_a_flat_fill(tmp_path):
    b = tmp_path / "run"
    (b / "frames").mkdir(parents=True)
    (b / "frames.csv").write_text("index,t_ns,file\n")
    (b / "speed.csv").write_text("t_ns,speed_mps,distance_m\n0,0.5,0.0\n")
    CameraModel.default().save(b / "camera.yaml")
    h, w = 300, 600
    valid = np.ones((h, w), bool)
    valid[:60] = False
    with StripStore.create(b, mm_per_px=1.0, tile_px=256) as store:
        store.set_mapping(RunMapping.uniform(1.0, 1.0, w))
        store.write_region(0, 0, _road(h, w), valid)
    seen = []

    def detect(bgr):
        seen.append(bgr.copy())
        return np.zeros(bgr.shape[:2], np.uint8)

    run_hfr(b, HfrOptions(variant="yolo", progress=False), say=lambda m: None, detector=lambda name: detect)
    assert seen
    # every window holds strip rows 0..59 (no-data) at its rows 64..123 or lower: those windows
    # over the top edge show textured road there, not one flat colour
    top = [im for im in seen if im.shape[0] >= 124]
    assert len(top) >= 3
    for im in top[:3]:
        assert im[70:120].reshape(-1, 3).std(axis=0).min() > 5.0
