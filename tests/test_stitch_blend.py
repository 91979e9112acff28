"""Blending at the stitching frontier: alpha ramp, no repaint of settled strip, pyramid option."""
import numpy as np
import pytest

from vision.blend import BlendParams, FrontierBlender, pyramid_blend
from vision.strip_store import StripStore


def _bev(value, h=60, w=80):
    return np.full((h, w, 3), value, np.uint8)


@pytest.mark.parametrize("levels", [0, 3])
def test_new_frame_takes_over_smoothly_at_the_frontier(tmp_path, levels):
    with StripStore.create(tmp_path, 1.0, tile_px=64) as store:
        bl = FrontierBlender(store, BlendParams(sigma_px=4.0, pyramid_levels=levels))
        bl.paint(_bev(50), np.eye(3), (0, 80))                       # old map: u in [0, 80)
        shift = np.array([[1, 0, 40.0], [0, 1, 0], [0, 0, 1]])       # new frame overlaps u in [40, 80)
        res = bl.paint(_bev(150), shift, (0, 80))
        img, valid = store.read_region(0, 0, 120, 60)
    row = img[30, :, 0].astype(int)
    assert valid[:, :120].all()
    assert (row[:60] == 50).all()                                    # deep inside the old map: untouched
    tol = 0 if levels == 0 else 5                                    # the pyramid spreads low frequencies
    assert (np.abs(row[85:] - 150) <= tol).all()                     # beyond the old boundary: new frame
    ramp = row[60:85]
    assert np.all(np.diff(ramp) >= -1) and ramp[0] < ramp[-1]        # monotone hand-over
    assert res.overlap_px > 0 and res.seam_residual == pytest.approx(0.0)   # a pure exposure step


def test_seam_residual_ignores_exposure_but_not_content(tmp_path):
    rng = np.random.default_rng(0)
    tex = rng.integers(60, 120, (60, 160, 3), dtype=np.uint8)
    with StripStore.create(tmp_path, 1.0, tile_px=64) as store:
        bl = FrontierBlender(store, BlendParams(sigma_px=4.0))
        bl.paint(tex[:, :80], np.eye(3), (0, 80))
        brighter = np.clip(tex[:, 40:120].astype(int) + 30, 0, 255).astype(np.uint8)
        shift = np.array([[1, 0, 40.0], [0, 1, 0], [0, 0, 1]])
        same = bl.paint(brighter, shift, (0, 80))
    with StripStore.create(tmp_path / "b", 1.0, tile_px=64) as store:
        bl = FrontierBlender(store, BlendParams(sigma_px=4.0))
        bl.paint(tex[:, :80], np.eye(3), (0, 80))
        other = bl.paint(rng.integers(60, 120, (60, 80, 3), dtype=np.uint8), shift, (0, 80))
    assert same.seam_residual < 1.0 < 10 < other.seam_residual


def test_pyramid_blend_matches_alpha_on_flat_images():
    a, b = np.full((37, 53, 3), 200, np.float32), np.full((37, 53, 3), 100, np.float32)
    alpha = np.tile(np.linspace(0, 1, 53, dtype=np.float32), (37, 1))
    out = pyramid_blend(a, b, alpha, 3)[18, :, 0]
    plain = 100 + 100 * alpha[18]
    assert np.all(np.diff(out) > 0) and 100 <= out.min() and out.max() <= 200
    assert np.abs(out[15:38] - plain[15:38]).max() < 3     # the same hand-over away from the borders
