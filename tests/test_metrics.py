"""vision.metrics on synthetic shapes whose answers are known by construction."""
import math

import cv2
import numpy as np
import pytest

from vision import metrics as M


def bar(h=100, w=400, y=50, x0=50, x1=350, width=7):
    m = np.zeros((h, w), bool)
    m[y - width // 2: y + width // 2 + 1, x0:x1] = True
    return m


def test_pixel_scores_exact_known_counts():
    truth = np.zeros((10, 10), bool)
    truth[2:4, 2:8] = True            # 12 px
    pred = np.zeros_like(truth)
    pred[3:5, 2:8] = True             # 12 px, 6 overlap
    s = M.pixel_scores(pred, truth)
    assert s["precision"] == pytest.approx(0.5)
    assert s["recall"] == pytest.approx(0.5)
    assert s["f1"] == pytest.approx(0.5)
    assert s["iou"] == pytest.approx(6 / 18)


def test_pixel_scores_tolerance_forgives_a_one_pixel_shift_not_a_far_one():
    truth = bar(width=1)
    shifted = np.roll(truth, 2, axis=0)
    assert M.pixel_scores(shifted, truth)["f1"] == 0.0
    assert M.pixel_scores(shifted, truth, tol_px=2)["f1"] == pytest.approx(1.0)
    far = np.roll(truth, 3, axis=0)
    assert M.pixel_scores(far, truth, tol_px=2)["f1"] == 0.0


def test_pixel_counts_add_over_a_set_and_uint8_masks_accepted():
    a = M.pixel_counts(bar().astype(np.uint8) * 255, bar())
    b = M.pixel_counts(np.zeros((100, 400), np.uint8), bar())
    tot = a + b
    assert tot.recall == pytest.approx(0.5) and tot.precision == pytest.approx(1.0)


def test_empty_prediction_and_truth_conventions():
    z = np.zeros((20, 20), bool)
    assert M.pixel_scores(z, z) == {"precision": 1.0, "recall": 1.0, "f1": 1.0, "iou": 1.0}
    assert M.pixel_scores(z, bar(20, 20, 10, 2, 18, 1))["f1"] == 0.0
    with pytest.raises(ValueError, match="shape"):
        M.pixel_scores(z, np.zeros((21, 20), bool))


def test_skeleton_of_bar_is_one_pixel_line():
    sk = M.skeletonize(bar(width=9))
    assert (sk.sum(axis=0)[60:340] == 1).all()        # one pixel per column inside
    assert M.branch_points(sk) == 0


def test_synthetic_crack_of_known_length_and_width_within_5_percent():
    # A straight crack 300 px long and 7 px wide, and a diagonal one.
    m = bar(width=7)
    c = M.measure_crack(m)
    assert c.length_px == pytest.approx(300, rel=0.05)
    assert c.mean_width_px == pytest.approx(7, rel=0.05)
    assert c.max_width_px == pytest.approx(7, rel=0.05)
    d = np.zeros((400, 400), np.uint8)
    cv2.line(d, (50, 50), (330, 330), 255, thickness=5)
    c = M.measure_crack(d > 0)
    true_len = math.hypot(280, 280) + 5       # round-capped line: plus one width
    assert c.length_px == pytest.approx(true_len, rel=0.05)
    true_width = (d[200] > 0).sum() / math.sqrt(2)   # cv2 draws a diagonal "5" wider
    assert c.mean_width_px == pytest.approx(true_width, rel=0.05)
    assert c.in_mm(0.5)["length_mm"] == pytest.approx(c.length_px * 0.5)


def test_curved_crack_length_within_5_percent():
    m = np.zeros((300, 500), np.uint8)
    r = 200.0
    cv2.ellipse(m, (250, 280), (int(r), int(r)), 0, 200, 340, 255, thickness=3)
    arc = r * math.radians(140) + 3
    assert M.measure_crack(m > 0).length_px == pytest.approx(arc, rel=0.05)


def test_branches_count_junctions():
    m = np.zeros((200, 200), np.uint8)
    cv2.line(m, (20, 100), (180, 100), 255, 3)      # a T and a cross: 2 junctions
    cv2.line(m, (60, 100), (60, 20), 255, 3)
    cv2.line(m, (140, 40), (140, 160), 255, 3)
    assert M.branch_points(M.skeletonize(m > 0)) == 2


def test_logical_count_merges_small_gaps_and_drops_specks():
    m = bar(width=3)
    m[:, 190:193] = False                 # a 3 px gap: same crack
    m[10:12, 10:12] = True                # a speck
    assert M.logical_crack_count(m, gap_px=5) == 1
    m2 = bar(width=3)
    m2[:, 150:200] = False                # a 50 px gap: two cracks
    assert M.logical_crack_count(m2, gap_px=5) == 2


def test_run_summary_sci_continuity_and_widths():
    m = np.zeros((100, 600), bool)
    m[20:25, 50:350] = True               # 300 long, 5 wide
    m[70:73, 400:500] = True              # 100 long, 3 wide
    s = M.measure_cracks(m)
    assert s.count == 2
    assert s.total_length_px == pytest.approx(400, rel=0.05)
    assert s.sci == pytest.approx(300 / 400, rel=0.05)
    assert s.continuity_px == pytest.approx(200, rel=0.05)
    assert s.mean_width_px == pytest.approx((5 * 300 + 3 * 100) / 400, rel=0.05)
    assert s.max_width_px == pytest.approx(5, rel=0.05)
    assert s.branches == 0
    assert M.measure_cracks(np.zeros((10, 10), bool)).count == 0


def test_cl_dice_rewards_topology():
    truth = bar(width=5)
    assert M.cl_dice(truth, truth) == pytest.approx(1.0)
    broken = truth.copy()
    broken[:, 100:300] = False            # most of the crack missing
    assert M.cl_dice(broken, truth) < 0.6
    thick = bar(width=15)                 # too thick but topologically right
    assert M.cl_dice(thick, truth) > 0.95


def test_detection_states():
    truth = bar(width=3)
    assert M.detection_state(truth, truth) == "Success"
    assert M.detection_state(np.zeros_like(truth), truth) == "Omission"
    noisy = truth | np.pad(np.ones((90, 60), bool), ((0, 10), (340, 0)))
    assert M.detection_state(noisy, truth) == "Noise"
    wrong = np.zeros_like(truth)
    wrong[5:8, :] = True
    assert M.detection_state(wrong, truth) == "Failure"
    z = np.zeros_like(truth)
    assert M.detection_state(z, z) == "Success"
    assert M.detection_state(truth, z) == "Noise"
