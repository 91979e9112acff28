"""Issue 13: widths through the strip's blur, depths local to a crack, lengths through the gaps a
crack is joined across (vision.survey.measure, vision.crack_measure, vision.hfr.crack_index)."""
import cv2
import numpy as np
import pytest

from vision import crack_measure as CM
from vision.hfr.crack_index import CrackIndex
from vision.survey import measure as W
from vision.survey.classify import classify_cracks
from vision.survey.config import load_survey_config

S = 8            # supersampling of the painted cracks


def _paint(h, w, segments):
    """Coverage (0..1) and depth map of flat-bottomed cracks: segments of (x0, y0, x1, y1, width_px, depth)."""
    cover = np.zeros((h, w), np.float32)
    dark = np.zeros((h, w), np.float32)
    for x0, y0, x1, y1, wpx, depth in segments:
        big = np.zeros((h * S, w * S), np.uint8)
        cv2.line(big, (x0 * S, y0 * S), (x1 * S, y1 * S), 255, max(1, int(round(wpx * S))))
        c = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
        cover = np.maximum(cover, c)
        dark = np.maximum(dark, c * depth)
    return cover, dark


def _road(dark, sigma_px, seed=0):
    img = cv2.GaussianBlur(150.0 * (1.0 - dark), (0, 0), sigma_px)
    return (img + np.random.default_rng(seed).normal(0, 2, img.shape)).astype(np.float32)


def _index(mask, grey, gap_px=25):
    idx = CrackIndex(bin_px=10, gap_px=gap_px, min_length_px=0)
    h, w = mask.shape
    idx.add_tile((0, 0), 0, 0, mask, (0, h, 0, w), None, grey, None)
    return idx.finish(), idx


def test_a_blurred_crack_reads_its_width_with_the_strips_psf():
    """A crack 3 px wide, then 10 px, and a hairline beside it, blurred like the simulator's strips
    (Gaussian 1.3 px, bench/RESULTS.md, Survey). The blur lowers the 3 px part's centre darkening to
    3/4 of the depth; read as the depth, it made every width too wide (3 px read ~3.6). The PSF is read
    from the strip (the hairline) and the depth only where the crack is wide enough to show it."""
    h, w = 260, 800
    cover, dark = _paint(h, w, [(20, 70, 400, 72, 3.0, 0.5), (400, 72, 780, 74, 10.0, 0.5), (20, 200, 780, 205, 0.5, 0.5)])
    (crack, hair), idx = _index(cover > 0.3, _road(dark, 1.3))
    if crack.cells[:, 1].mean() > hair.cells[:, 1].mean():
        crack, hair = hair, crack
    assert crack.depth == pytest.approx(0.5, abs=0.04)
    thin = crack.cells[(crack.cells[:, 0] > 40) & (crack.cells[:, 0] < 380)]
    true_thin = float(cover[:130, 40:380].sum()) / 340
    assert np.median(thin[:, 3]) == pytest.approx(true_thin, abs=0.3)
    wide = crack.cells[(crack.cells[:, 0] > 420) & (crack.cells[:, 0] < 760)]
    assert np.median(wide[:, 3]) == pytest.approx(float(cover[:130, 420:760].sum()) / 340, abs=0.4)
    assert idx.psf_sigma_px == pytest.approx(1.3, abs=0.3)


def test_box_width_inverts_the_blur_of_a_flat_bottomed_crack():
    from math import erf
    sigma = 1.3
    for wpx in (1.0, 3.0, 6.0, 12.0):
        wobs = wpx / erf(wpx / (2 * np.sqrt(2) * sigma))
        assert float(W.box_width(np.array([wobs]), sigma)[0]) == pytest.approx(wpx, rel=1e-3)


def test_a_faint_crack_run_into_a_deep_one_keeps_its_own_depth():
    """One crack, faint (depth 0.25, 6 px) for half its length and deep (0.6, 8 px) for the other
    (and a hairline beside it, as roads have, that shows the blur): with one depth per crack one
    half's widths were off by the ratio of the depths (the simulated survey's photograph cracks
    joined to a synthetic crack read 1.45 mm too narrow)."""
    h, w = 260, 1000
    cover, dark = _paint(h, w, [(20, 80, 500, 82, 6.0, 0.25), (500, 82, 980, 84, 8.0, 0.6), (20, 200, 980, 204, 0.5, 0.5)])
    crack, _ = sorted(_index(cover > 0.3, _road(dark, 1.0, seed=3))[0], key=lambda c: c.cells[:, 1].mean())
    cells = crack.cells
    faint = cells[(cells[:, 0] > 40) & (cells[:, 0] < 380), 3]
    deep = cells[(cells[:, 0] > 620) & (cells[:, 0] < 960), 3]
    assert np.median(faint) == pytest.approx(float(cover[:130, 40:380].sum()) / 340, abs=0.6)
    assert np.median(deep) == pytest.approx(float(cover[:130, 620:960].sum()) / 340, abs=0.6)


def _dashed(h=100, w=700, piece=50, gap=10, width=3):
    m = np.zeros((h, w), np.uint8)
    for a in range(20, w - 40, piece + gap):
        cv2.line(m, (a, h // 2), (min(a + piece - 1, w - 21), h // 2), 1, width)
    return m > 0


def test_a_crack_broken_by_short_gaps_runs_through_them():
    """Pieces 50 px long, 10 px apart: one crack under the 25 mm rule, and as long as the line they
    lie on (the pieces alone were 17 % short); tile by tile the same; gaps beyond the rule join nothing."""
    m = _dashed()
    ys, xs = np.nonzero(m)
    extent = xs.max() - xs.min() + 1
    (one,), _ = _index(m, None)
    assert one.length_px == pytest.approx(extent, rel=0.02)
    for cut in (300, 306, 333):                         # inside a piece, inside a gap
        idx = CrackIndex(bin_px=10, gap_px=25, min_length_px=0)
        for k, (a, b) in enumerate(((0, cut), (cut, m.shape[1]))):
            wa, wb = max(a - 64, 0), min(b + 64, m.shape[1])
            idx.add_tile((k, 0), wa, 0, m[:, wa:wb], (0, m.shape[0], a - wa, b - wa))
        (c,) = idx.finish()
        assert c.length_px == pytest.approx(one.length_px, abs=1.0)
        assert c.cells[:, 2].sum() == pytest.approx(c.length_px, rel=1e-6)
    # the speck rule stays the rover's, on the crack's own pixels: two 36 px pieces 15 px apart are
    # one crack ~87 px long, but 72 px of detection, unsure: a speck
    two = np.zeros((60, 200), np.uint8)
    cv2.line(two, (20, 30), (55, 30), 1, 3)
    cv2.line(two, (71, 30), (106, 30), 1, 3)
    (c,), _ = _index(two > 0, None)
    c.confidence = 0.3
    assert c.length_px > 80 and c.length_px - c.gap_px < 80
    rec = classify_cracks([c], lambda uv: np.asarray(uv, float).reshape(-1, 2) / 1000, 1.0, load_survey_config())[0]
    assert not rec.confirmed and not rec.counted
    apart = _dashed(gap=40)
    cracks, _ = _index(apart, None)
    assert len(cracks) > 1
    assert sum(c.length_px for c in cracks) == pytest.approx(CM.crack_length_px(apart), rel=1e-6)


@pytest.mark.parametrize("name", ["013", "063", "100"])
def test_a_real_crack_cut_by_a_short_gap_keeps_its_length(name):
    """A CrackForest photograph's labelled crack with 12 px cut out of it (the detector's masks break
    so: 487 gaps of 8 px on average on the simulated survey): the length of the crack it is still one
    of comes back to within a few pixels of the uncut crack's, instead of losing the cut."""
    m = cv2.imread(f"tests/data/cfd/masks/{name}.png", cv2.IMREAD_GRAYSCALE) > 0
    m = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    crack = lab == k
    (whole,), _ = _index(crack, None, gap_px=0)
    ys, xs = np.nonzero(crack)
    if stats[k, cv2.CC_STAT_WIDTH] >= stats[k, cv2.CC_STAT_HEIGHT]:
        mid = int(np.median(xs))
        cut = crack.copy()
        cut[:, mid:mid + 12] = False
    else:
        mid = int(np.median(ys))
        cut = crack.copy()
        cut[mid:mid + 12, :] = False
    pieces, _ = _index(cut, None, gap_px=25)
    joined = max(pieces, key=lambda c: c.length_px)
    assert joined.length_px == pytest.approx(whole.length_px, abs=6.0)
    assert sum(c.length_px for c in _index(cut, None, gap_px=0)[0]) < whole.length_px - 8
