"""The ablation variants on real CrackForest photographs (tests/data/cfd, held-back split).

The seed detector is replaced by a coarse one built from the labels (fat, with a piece
missing), so these tests do not depend on the trained model; the trained-model figures
are in bench/RESULTS.md. The shipped vision/hfr/calibrated.yaml is calibrated for the
trained model's thin seeds; for these fat ones the thresholds are those tools/calibrate_hfr
finds with ``--seeds coarse-truth`` on the training split (k1 0.5, k2 0.75).
"""
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.hfr.calibrate import coarse_truth_seed
from vision import metrics as M
from vision.hfr.refine import load_hfr_config
from vision.refine_variants import VARIANT_PLAN, make_variant

DATA = Path(__file__).parent / "data" / "cfd"
STEMS = sorted(p.stem for p in (DATA / "images").glob("*.jpg"))


def _pairs():
    out = []
    for s in STEMS:
        img = cv2.imread(str(DATA / "images" / f"{s}.jpg"))
        truth = cv2.imread(str(DATA / "masks" / f"{s}.png"), cv2.IMREAD_GRAYSCALE) > 127
        out.append((img, truth))
    return out


@pytest.fixture(scope="module")
def scored():
    pairs = _pairs()
    assert len(pairs) >= 4
    rng = np.random.default_rng(3)
    seeds = {id(img): coarse_truth_seed(img, truth, rng).astype(np.uint8) * 255 for img, truth in pairs}
    base = lambda img: seeds[id(img)]
    cfg = load_hfr_config()
    cfg.morphology.k1, cfg.morphology.k2 = 0.5, 0.75
    # the method's stages for fat seeds: ridge growth on, no boundary snap
    cfg.morphology.grow_steps, cfg.boundary.band_px = 40, 0
    res = {}
    for name in ("yolo", "yolo+dilation", "yolo+erosion", "yolo+hfr"):
        fn = base if name == "yolo" else make_variant(name, cfg=cfg, base=base)
        exact, tol = M.PixelCounts(), M.PixelCounts()
        for img, truth in pairs:
            pred = fn(img)
            assert pred.dtype == np.uint8 and set(np.unique(pred)) <= {0, 255}
            exact += M.pixel_counts(pred, truth)
            tol += M.pixel_counts(pred, truth, 2)
        res[name] = (exact, tol)
    return res


def test_full_refinement_beats_its_seeds_on_f1_and_iou(scored):
    e0, t0 = scored["yolo"]
    e1, t1 = scored["yolo+hfr"]
    assert e1.f1 > e0.f1 + 0.1 and e1.iou > e0.iou + 0.1
    assert t1.f1 > t0.f1


def test_dilation_raises_recall_and_erosion_raises_precision(scored):
    assert scored["yolo+dilation"][0].recall > scored["yolo"][0].recall
    assert scored["yolo+erosion"][0].precision > scored["yolo"][0].precision + 0.2


def test_variant_registry():
    assert set(VARIANT_PLAN) == {"yolo+dilation", "yolo+erosion", "yolo+hfr", "hfr-only"}
    with pytest.raises(KeyError, match="unknown refinement variant"):
        make_variant("yolo+magic", base=lambda img: img[..., 0])
    from vision.segmenters import NAMES
    assert set(VARIANT_PLAN) <= set(NAMES)


def test_hfr_only_runs_on_the_classical_detector():
    img, truth = _pairs()[0]
    pred = make_variant("hfr-only")(img)
    assert pred.shape == truth.shape and M.pixel_scores(pred, truth, 2)["f1"] > 0.3


def test_shipped_model_and_calibration_refine_above_the_detector():
    """The shipped detector's seeds (with its mask probability) and the shipped HFR file: the
    refinement must not be worse than what it refines, on these held-back photos (rover-eval:
    yolo 0.666 / 0.499, yolo+hfr 0.680 / 0.516, exact F1 / IoU)."""
    from vision.segmenters import yolo_seed_maps
    seeds = yolo_seed_maps()
    cache = {}
    def base(img):
        if id(img) not in cache:
            cache[id(img)] = seeds(img)
        return cache[id(img)]
    pairs = _pairs()
    res = {}
    for name in ("yolo", "yolo+dilation", "yolo+erosion", "yolo+hfr"):
        fn = (lambda img: base(img)[0]) if name == "yolo" else make_variant(name, base=base)
        exact = M.PixelCounts()
        for img, truth in pairs:
            exact += M.pixel_counts(fn(img), truth)
        res[name] = exact
    assert res["yolo+hfr"].f1 > res["yolo"].f1 and res["yolo+hfr"].iou > res["yolo"].iou
    assert res["yolo+dilation"].recall > res["yolo"].recall + 0.01
    assert res["yolo+erosion"].precision > res["yolo"].precision + 0.01
