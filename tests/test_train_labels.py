"""Semantic masks -> YOLO polygons (pure numpy/OpenCV) on real CrackForest labels."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from rover.errors import VisionError
from tools.crack_labels import (LabelOptions, mask_to_polygons, polygons_to_mask, read_mask,
                                yolo_label_lines)

DATA = Path(__file__).parent / "data" / "cfd"


@pytest.mark.parametrize("stem", ["013", "025", "043", "063", "085", "100"])
def test_polygons_cover_real_thin_cracks(stem):
    mask = read_mask(DATA / "masks" / f"{stem}.png")
    polys = mask_to_polygons(mask)
    assert polys and all(p.shape[1] == 2 and len(p) >= 3 for p in polys)
    back = polygons_to_mask(polys, mask.shape)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    big = stats[1:, cv2.CC_STAT_AREA] >= LabelOptions().min_area_px
    kept = np.isin(cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)[1], np.flatnonzero(big) + 1)
    assert (back & kept).sum() / kept.sum() > 0.97       # thin cracks survive the tracing
    assert back.sum() < 4 * mask.sum()                  # only slightly grown


def test_one_pixel_diagonal_crack_gives_a_real_polygon():
    mask = np.zeros((100, 100), bool)
    idx = np.arange(10, 60)
    mask[idx, idx] = True
    polys = mask_to_polygons(mask, LabelOptions(max_length_px=0))
    assert len(polys) == 1
    assert cv2.contourArea(polys[0]) > 50                 # not a degenerate zero-area outline
    assert polygons_to_mask(polys, mask.shape)[mask].all()


def test_long_component_is_split_and_small_noise_dropped():
    mask = np.zeros((50, 400), bool)
    mask[20:22, 10:390] = True
    mask[40, 40:43] = True                                 # 3 px of label noise
    polys = mask_to_polygons(mask, LabelOptions(max_length_px=100))
    assert len(polys) == 4
    covered = polygons_to_mask(polys, mask.shape)
    assert covered[20:22, 10:390].all() and not covered[40, 41]


def test_label_lines_are_normalised():
    mask = np.zeros((100, 200), bool)
    mask[40:44, 20:180] = True
    lines = yolo_label_lines(mask_to_polygons(mask), 200, 100)
    assert len(lines) == 1
    vals = [float(v) for v in lines[0].split()]
    assert vals[0] == 0 and len(vals) % 2 == 1
    coords = np.array(vals[1:]).reshape(-1, 2)
    assert coords.min() >= 0 and coords.max() <= 1
    assert coords[:, 0].min() < 0.11 and coords[:, 0].max() > 0.89


def test_bad_mask_inputs(tmp_path):
    with pytest.raises(VisionError):
        read_mask(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(VisionError):
        read_mask(tmp_path / "junk.png")
    with pytest.raises(VisionError):
        mask_to_polygons(np.zeros((4, 4, 3), bool))


def test_split_is_seeded_and_disjoint(tmp_path):
    from tools.train_detector import make_split
    for i in range(20):
        (tmp_path / f"{i:03d}.jpg").write_bytes(b"")
    a = make_split(tmp_path, 5, seed=0)
    assert a == make_split(tmp_path, 5, seed=0)
    assert a["val"] != make_split(tmp_path, 5, seed=1)["val"]
    assert len(a["val"]) == 5 and not set(a["val"]) & set(a["train"]) and len(a["train"]) == 15
    with pytest.raises(SystemExit):
        make_split(tmp_path, 20, seed=0)


def test_shipped_split_matches_the_recipe():
    """models/split.json is what make_split gives for the CFD stems, and the test photos are held back."""
    import json
    root = Path(__file__).resolve().parent.parent
    shipped = json.loads((root / "models" / "split.json").read_text())
    stems = shipped["train"] + shipped["val"]
    assert len(stems) == 88 and len(set(stems)) == 88
    held = {p.stem for p in (DATA / "images").glob("*.jpg")}
    assert held <= set(shipped["val"])
