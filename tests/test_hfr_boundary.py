"""The boundary snap (vision.hfr.boundary): edges move to where the image puts them, by at
most band_px, and nothing farther away is added or removed."""
import dataclasses

import numpy as np

from vision.hfr.boundary import BoundaryParams, snap_boundary
from vision.hfr.refine import HfrConfig, analyse, condition


def _road(crack_half_px: int, seed_half_px: int, seed=0):
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(150, 6, (120, 160)), 0, 255)
    truth = np.zeros((120, 160), bool)
    truth[:, 80 - crack_half_px:80 + crack_half_px + 1] = True
    img[truth] = rng.normal(60, 6, truth.sum())
    seed_mask = np.zeros_like(truth)
    seed_mask[10:110, 80 - seed_half_px:80 + seed_half_px + 1] = True
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2), truth, seed_mask


def _cols(mask):
    return int(mask[60].sum())


def test_a_thin_seed_on_a_wide_crack_widens_by_the_band():
    img, truth, seed = _road(crack_half_px=4, seed_half_px=1)
    a = analyse(img, seed, HfrConfig())
    psi = a.membership.psi
    y0, y1, x0, x1 = a.box
    c0 = a.c0
    out = snap_boundary(c0, psi, a.roi, BoundaryParams(band_px=1, psi_min=0.3))
    assert _cols(c0) == 3 and _cols(out) == 5            # one pixel each side, inside the crack
    assert (a.full(out) <= truth | a.full(c0)).all()    # nothing outside the dark band
    wide = snap_boundary(c0, psi, a.roi, BoundaryParams(band_px=3, psi_min=0.3))
    assert _cols(wide) == 9


def test_a_fat_seed_on_a_hairline_is_trimmed_to_it():
    img, truth, seed = _road(crack_half_px=0, seed_half_px=2)
    cfg = HfrConfig()
    a = analyse(img, seed, cfg)
    out = snap_boundary(a.c0, a.membership.psi, a.roi, BoundaryParams(band_px=2, psi_min=0.3))
    # the grey image is smoothed (sigma 0.7 px) first, so the hairline's neighbours darken too
    assert _cols(a.c0) == 5 and _cols(out) == 3 and a.full(out)[60, 80]
    assert not a.full(out)[:, [78, 82]].any()


def test_off_by_default_and_the_full_pipeline_applies_it_last():
    assert BoundaryParams().band_px == 0
    img, truth, seed = _road(crack_half_px=4, seed_half_px=1)
    cfg = HfrConfig()
    cfg = dataclasses.replace(cfg, morphology=dataclasses.replace(cfg.morphology, grow_steps=0, protect_min=0.0))
    a = analyse(img, seed, cfg, probability=seed.astype(np.float32))
    plain = condition(a, cfg).mask
    snapped = condition(a, dataclasses.replace(cfg, boundary=BoundaryParams(band_px=1, psi_min=0.3))).mask
    assert _cols(plain) == 3 and _cols(snapped) == 5
    # the ablation stages stay the method's: no snap in them
    assert _cols(condition(a, dataclasses.replace(cfg, boundary=BoundaryParams(1, 0.3)), "erosion").mask) == 3


def test_an_empty_mask_stays_empty():
    z = np.zeros((10, 10), bool)
    assert not snap_boundary(z, np.ones((10, 10), np.float32), ~z, BoundaryParams(1, 0.3)).any()


def test_the_snap_can_be_kept_to_wide_cracks():
    # a hairline (3 px) and a wide crack (11 px) in one mask; the image says no band pixel is crack
    mask = np.zeros((60, 80), bool)
    mask[10:13, 5:75] = True
    mask[30:41, 5:75] = True
    psi = np.zeros(mask.shape)
    roi = np.ones(mask.shape, bool)
    everywhere = snap_boundary(mask, psi, roi, BoundaryParams(band_px=1, psi_min=0.3))
    assert everywhere[10:13, 20:60].sum(axis=0).max() == 1   # the hairline thinned to its centre row
    wide_only = snap_boundary(mask, psi, roi, BoundaryParams(band_px=1, psi_min=0.3, min_half_width_px=3.0))
    assert wide_only[10:13, 20:60].all()                 # left as the watershed gave it
    assert not wide_only[30, 20:60].any() and not wide_only[40, 20:60].any()   # the wide crack's edge re-decided
    assert wide_only[31:40, 20:60].all()
