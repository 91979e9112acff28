"""vision.survey: the crack rule, classes, sections, the D6433 fit, sub-pixel widths, settings."""
import math

import cv2
import numpy as np
import pytest

from core.errors import ConfigError
from vision import metrics as M
from vision.hfr.crack_index import CrackIndex
from vision.survey import deduct
from vision.survey.classify import classify_cracks, orientation_of, principal_angle_deg
from vision.survey.config import load_survey_config
from vision.survey.measure import cross_profiles, crack_depth, profile_histogram
from vision.survey.sections import Coverage, section_edges, summarise

to_run = lambda uv: np.asarray(uv, float).reshape(-1, 2) * [0.001, -0.001]     # 1 mm/px, y left = -v


# ---- the D6433 fit -------------------------------------------------------------------
@pytest.mark.parametrize("sev", ["L", "M", "H"])
def test_deduct_fit_matches_every_tabulated_point(sev):
    for d, dv in deduct.POINTS[sev]:
        assert deduct.deduct_value(d, sev) == pytest.approx(dv, abs=1.0), (sev, d)


def test_deduct_is_monotone_zero_at_zero_and_ordered_by_severity():
    ds = np.logspace(-2, 2.3, 200)
    for s in "LMH":
        v = [deduct.deduct_value(d, s) for d in ds]
        assert np.all(np.diff(v) >= 0)
        assert deduct.deduct_value(0.0, s) == 0.0
    for d in (0.5, 5.0, 50.0):
        assert deduct.deduct_value(d, "L") < deduct.deduct_value(d, "M") < deduct.deduct_value(d, "H")


def test_deduct_points_are_the_digitised_figure_and_held_past_its_end():
    # readings of the D6433 L&T figure (pavement_condition_index gem): the old by-eye points had
    # H at 10 % as 40 and L at 30 % as 19
    assert deduct.deduct_value(10.0, "H") == pytest.approx(60.9, abs=0.01)
    assert deduct.deduct_value(30.0, "L") == pytest.approx(28.5, abs=0.01)
    assert deduct.deduct_value(3.0, "M") == pytest.approx(17.2, abs=1.5)     # between 14.1 (2 %) and 20.0 (4 %)
    assert deduct.deduct_value(300.0, "M") == deduct.deduct_value(30.0, "M") == pytest.approx(44.4)
    assert deduct.beyond_curve(31.0) and not deduct.beyond_curve(30.0)
    assert deduct._cdv(100.0, 2) == pytest.approx(69.8) and deduct._cdv(100.0, 3) == pytest.approx(63.0)
    assert "pavement_condition_index" in deduct.SOURCE


def test_corrected_deduct_one_deduct_is_itself_and_more_are_corrected_down():
    assert deduct.corrected_deduct([12.0, 1.5]) == pytest.approx(13.5)        # only one above 2: the total
    three = deduct.corrected_deduct([20.0, 15.0, 10.0])
    assert 20.0 <= three < 45.0                                             # at least the largest, below the sum
    dvs, cdv, pci = deduct.partial_pci({"L": 0.0, "M": 0.0, "H": 0.0})
    assert cdv == 0.0 and pci == 100.0


# ---- settings ------------------------------------------------------------------------
def test_default_settings_and_bad_ones_name_the_key(tmp_path):
    c = load_survey_config()
    assert c.crack_rule.join_gap_mm == 25 and c.crack_rule.min_length_mm == 25 and c.crack_rule.min_width_mm == 1
    assert c.severity_mm == (10.0, 75.0) and c.width_band_names() == ["<3", "3-6", "6-10", ">10"]
    f = tmp_path / "survey.yaml"
    f.write_text("lane:\n  bands:\n  - {zone: a, from_m: -1, to_m: 0.2}\n  - {zone: b, from_m: 0.1, to_m: 1}\n")
    with pytest.raises(ConfigError, match=r"survey.yaml.*lane.bands\[1\].*overlaps"):
        load_survey_config(f)
    f.write_text("lane:\n  bands:\n  - {zone: a, from_m: -1, to_m: 0.0}\n  - {zone: b, from_m: 0.1, to_m: 1}\n")
    with pytest.raises(ConfigError, match=r"lane.bands\[1\].*gap"):
        load_survey_config(f)
    f.write_text("section_length_m: 0\n")
    with pytest.raises(ConfigError, match="section_length_m"):
        load_survey_config(f)
    f.write_text("width_bands_mm: [3, 2]\n")
    with pytest.raises(ConfigError, match="width_bands_mm"):
        load_survey_config(f)
    f.write_text("crack_rule: {join_gap: 3}\n")
    with pytest.raises(ConfigError, match="crack_rule.join_gap"):
        load_survey_config(f)


def test_section_longer_than_the_run_is_refused_and_the_default_fits_a_short_run():
    cfg = load_survey_config(None, {"section_length_m": 15.0})
    with pytest.raises(ConfigError, match="section_length_m.*longer than the run"):
        section_edges(0.0, 12.0, cfg)
    e = section_edges(0.0, 4.0, load_survey_config())
    assert list(e) == [0.0, 4.0]
    e = section_edges(1.0, 26.0, load_survey_config())
    assert list(e) == [1.0, 11.0, 21.0, 26.0]
    assert list(section_edges(1.0, 22.0, load_survey_config())) == [1.0, 11.0, 22.0]     # a 1 m stub joins


# ---- classes -------------------------------------------------------------------------
def test_orientation_within_20_degrees():
    assert orientation_of(19.9, 20) == "longitudinal" and orientation_of(70.1, 20) == "transverse"
    assert orientation_of(45, 20) == "other"
    x = np.linspace(0, 1, 50)
    assert principal_angle_deg(np.c_[x, 0.1 * x], np.ones(50)) == pytest.approx(math.degrees(math.atan(0.1)), abs=0.1)
    assert principal_angle_deg(np.c_[0.01 * x, -x], np.ones(50)) > 89


def _index_of(mask, grey=None):
    idx = CrackIndex(bin_px=10, gap_px=25, min_length_px=0)
    h, w = mask.shape
    idx.add_tile((0, 0), 0, 0, mask, (0, h, 0, w), None, grey, None)
    return idx.finish()


def test_classes_of_three_cracks_and_the_rule():
    m = np.zeros((400, 1200), np.uint8)
    cv2.line(m, (20, 100), (900, 130), 1, 4)           # longitudinal, 4 px wide
    cv2.line(m, (1000, 20), (1010, 380), 1, 12)        # transverse, 12 px wide
    cv2.line(m, (100, 300), (115, 300), 1, 2)          # a 15 mm piece: listed apart
    cfg = load_survey_config(None, {"lane": {"vehicle_offset_m": 0.0}})
    recs = {round(r.chainage_start_m, 1): r for r in classify_cracks(_index_of(m > 0), to_run, 1.0, cfg)}
    lon, tr, short = recs[0.0], recs[1.0], recs[0.1]
    assert lon.orientation == "longitudinal" and lon.counted and lon.severity == "L" and lon.width_band == "3-6"
    assert tr.orientation == "transverse" and tr.severity == "M" and tr.width_band == ">10"
    assert not short.counted and "shorter than 25 mm" in short.apart_reason
    # lateral: v 100-130 px is y -0.10..-0.13 m (right of the vehicle's path): the 'between' band
    assert lon.zone == "between"
    cfg2 = load_survey_config(None, {"lane": {"vehicle_offset_m": -0.5}})
    lon2 = [r for r in classify_cracks(_index_of(m > 0), to_run, 1.0, cfg2) if r.orientation == "longitudinal"][0]
    assert lon2.zone == "right_wheel_path" and lon2.lane_y_m == pytest.approx(lon.lateral_m - 0.5, abs=1e-3)


def test_cracks_closer_than_the_gap_are_one():
    m = np.zeros((100, 600), np.uint8)
    cv2.line(m, (10, 50), (200, 50), 1, 3)
    cv2.line(m, (220, 50), (400, 50), 1, 3)            # 20 px gap: one crack
    cv2.line(m, (440, 50), (590, 50), 1, 3)            # 40 px gap: another
    assert len(_index_of(m > 0)) == 2


# ---- sections ------------------------------------------------------------------------
def test_a_crack_straddling_a_boundary_is_split_and_counted_once():
    m = np.zeros((200, 3000), np.uint8)
    cv2.line(m, (500, 100), (2500, 100), 1, 3)
    cracks = _index_of(m > 0)
    cfg = load_survey_config(None, {"section_length_m": 1.0})
    recs = classify_cracks(cracks, to_run, 1.0, cfg)
    cov = Coverage()
    cov.add(0, np.ones((200, 3000), bool))
    x, a = cov.by_chainage(to_run, 1.0)
    secs = summarise(recs, x, a, section_edges(0.0, 3.0, cfg))
    lengths = [s.total_length_m for s in secs]
    assert sum(lengths) == pytest.approx(recs[0].length_m, abs=1e-6)
    assert lengths[0] == pytest.approx(0.5, abs=0.02) and lengths[1] == pytest.approx(1.0, abs=0.02)
    assert lengths[2] == pytest.approx(0.5, abs=0.02)
    assert secs[1].area_m2 == pytest.approx(0.2, abs=1e-6)
    # density: metres of cracking per 100 m2 of surveyed area
    assert secs[1].density_pct["L"] == pytest.approx(100 * lengths[1] / 0.2, rel=1e-6)
    assert secs[1].deduct["L"] == pytest.approx(deduct.deduct_value(secs[1].density_pct["L"], "L"), abs=0.01)
    assert secs[1].pci_cracking_only < 100


# ---- sub-pixel width -----------------------------------------------------------------
@pytest.mark.parametrize("thin_px", [0.8, 1.6, 2.5])
def test_width_from_the_cross_profile_is_below_a_pixel(thin_px):
    """A crack thin at its left end and 5 px wide at its right end (cracks vary along their length:
    the wide part shows the full depth): the width of the thin part is read to a fraction of a pixel."""
    S = 8
    h, w = 120, 400
    big = np.zeros((h * S, w * S), np.float32)
    cv2.line(big, (0, 60 * S), (200 * S, 63 * S), 1.0, max(1, int(round(thin_px * S))))
    cv2.line(big, (200 * S, 63 * S), (w * S, 66 * S), 1.0, 5 * S)
    cover = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    true_w = float(cover[:, 30:170].sum()) / 140
    img = 150 * (1 - 0.5 * cover)
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + np.random.default_rng(0).normal(0, 2, img.shape)
    mask = cover > 0.3
    skel = M.skeletonize(mask)
    ys, xs = np.nonzero(skel)
    dist = M.distance_map(mask)
    p = cross_profiles(img.astype(np.float32), dist, skel, ys, xs)
    assert p.ok.mean() > 0.9
    depth = crack_depth(profile_histogram(p.area_px[p.ok], p.peak[p.ok]))
    assert depth == pytest.approx(0.5, abs=0.05)
    thin = p.ok & (xs > 30) & (xs < 170)
    est = float(np.median(p.area_px[thin])) / depth
    pixel = float(np.median(np.maximum(2 * dist[ys, xs][thin] - 1, 1)))
    assert abs(est - true_w) <= 0.25
    assert abs(est - true_w) < abs(pixel - true_w)


def test_rover_widths_come_from_the_profile_when_the_image_is_given():
    h, w = 120, 600
    S = 8
    big = np.zeros((h * S, w * S), np.float32)
    cv2.line(big, (20 * S, 60 * S), (300 * S, 60 * S), 1.0, int(1.5 * S))
    cv2.line(big, (300 * S, 60 * S), (580 * S, 60 * S), 1.0, int(4.5 * S))
    cover = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(150 * (1 - 0.6 * cover), (0, 0), 0.8).astype(np.float32)
    mask = cover > 0.3
    (c,) = _index_of(mask, img)
    true_mean = float(cover.sum()) / (560)
    assert c.depth == pytest.approx(0.6, abs=0.05)
    assert c.mean_width_px == pytest.approx(true_mean, abs=0.3)
    rec = classify_cracks([c], to_run, 1.0, load_survey_config())[0]
    assert rec.width_source == "profile"
    left = c.cells[c.cells[:, 0] < 280, 3]
    assert np.median(left) == pytest.approx(float(cover[:, 30:280].sum()) / 250, abs=0.3)


def test_a_crack_too_thin_to_show_its_depth_takes_the_runs():
    """Two cracks of one road: one 5 px wide, one 1.6 px wide all along (it never reaches its depth:
    on its own it read ~2.6 px); with the run's depth it reads its width."""
    S = 8
    h, w = 200, 500
    big = np.zeros((h * S, w * S), np.float32)
    cv2.line(big, (20 * S, 50 * S), (480 * S, 50 * S), 1.0, 5 * S)
    cv2.line(big, (20 * S, 150 * S), (480 * S, 153 * S), 1.0, int(1.6 * S))
    cover = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(150 * (1 - 0.5 * cover), (0, 0), 0.8) + np.random.default_rng(1).normal(0, 2, (h, w))
    idx = CrackIndex(bin_px=10, gap_px=25, min_length_px=0)
    idx.add_tile((0, 0), 0, 0, cover > 0.3, (0, h, 0, w), None, img.astype(np.float32), None)
    wide, thin = sorted(idx.finish(), key=lambda c: c.cells[:, 1].mean())
    true_thin = float(cover[100:, 40:460].sum()) / 420
    assert wide.depth == pytest.approx(0.5, abs=0.05) and thin.depth == pytest.approx(wide.depth, abs=0.05)
    assert thin.mean_width_px == pytest.approx(true_thin, abs=0.3)


def test_the_shipped_survey_file_is_the_defaults():
    from pathlib import Path
    shipped = load_survey_config(Path(__file__).resolve().parents[1] / "config" / "survey.yaml")
    assert shipped == load_survey_config()


def test_a_short_unsure_detection_is_a_speck_listed_apart():
    m = np.zeros((200, 600), np.uint8)
    cv2.line(m, (20, 50), (70, 50), 1, 3)              # 50 mm: under the 80 mm speck length
    cv2.line(m, (200, 150), (500, 150), 1, 3)          # 300 mm: a crack however unsure
    short, long_ = sorted(_index_of(m > 0), key=lambda c: c.u_min)
    for c in (short, long_):
        c.confidence = 0.3
    recs = classify_cracks([short, long_], to_run, 1.0, load_survey_config())
    assert not recs[0].counted and "speck" in recs[0].apart_reason and not recs[0].confirmed
    assert recs[1].counted and recs[1].confirmed
    short.confidence = 0.7                             # sure of it: a crack under the rule
    assert classify_cracks([short], to_run, 1.0, load_survey_config())[0].counted
    short.confidence = 0.3
    keep = load_survey_config(None, {"crack_rule": {"specks_apart": False, "faint_mm": 0.0}})
    assert classify_cracks([short], to_run, 1.0, keep)[0].counted


def test_a_faint_piece_shorter_than_faint_mm_is_listed_apart():
    m = np.zeros((200, 600), np.uint8)
    cv2.line(m, (20, 50), (170, 50), 1, 3)             # 150 mm: no speck, but under faint_mm
    cv2.line(m, (200, 150), (500, 150), 1, 3)          # 300 mm: over it
    short, long_ = sorted(_index_of(m > 0), key=lambda c: c.u_min)
    for c in (short, long_):
        c.confidence = 0.4
    cfg = load_survey_config(None, {"crack_rule": {"faint_mm": 250.0, "faint_confidence": 0.45}})
    recs = classify_cracks([short, long_], to_run, 1.0, cfg)
    assert not recs[0].counted and recs[0].apart_reason.startswith("faint") and recs[0].confirmed
    assert recs[1].counted
    short.confidence = 0.5
    assert classify_cracks([short], to_run, 1.0, cfg)[0].counted
    short.confidence = 0.4
    off = load_survey_config(None, {"crack_rule": {"faint_mm": 0.0}})
    assert classify_cracks([short], to_run, 1.0, off)[0].counted
