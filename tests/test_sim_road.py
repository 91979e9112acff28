"""The virtual road: deterministic, lazily built, crack truth aligned with its texture."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from drivers.sim.road import SHIPPED_PHOTOS, X_START_M, VirtualRoad
from core.config import SimRoadConfig
from core.errors import ConfigError


def small(**kw) -> SimRoadConfig:
    base = dict(length_m=6.0, width_m=1.0, resolution_mm=2.0, longitudinal_cracks=2, seed=3)
    base.update(kw)
    return SimRoadConfig(**base)


@pytest.fixture(scope="module")
def road() -> VirtualRoad:
    return VirtualRoad(small())


def test_same_seed_same_road_other_seed_other_road(road):
    again = VirtualRoad(small())
    other = VirtualRoad(small(seed=4))
    a, am = road.section(3)
    b, bm = again.section(3)
    c, _ = other.section(3)
    assert np.array_equal(a, b) and np.array_equal(am, bm)
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 5


def test_section_shape_and_grid(road):
    img, mask = road.section(0)
    assert img.shape == (500, 500, 3) and img.dtype == np.uint8      # 1 m x 1 m at 2 mm
    assert mask.shape == (500, 500) and mask.dtype == bool
    assert road.n_sections == 8                                      # -2 m .. 6 m
    # texture looks like asphalt: mid-grey with grain, not flat
    assert 90 < img.mean() < 170 and img.std() > 6


def test_texture_across_sections_is_the_concatenation(road):
    tex, mask = road.texture(X_START_M + 0.5, X_START_M + 1.5)
    s0, m0 = road.section(0)
    s1, m1 = road.section(1)
    assert tex.shape == (500, 500, 3)
    assert np.array_equal(tex, np.concatenate([s0[:, 250:], s1[:, :250]], axis=1))
    assert np.array_equal(mask, np.concatenate([m0[:, 250:], m1[:, :250]], axis=1))


def test_ground_to_texture_px_round_trip(road):
    xy = np.array([[0.123, 0.2], [2.5, -0.4]])
    uv = road.ground_to_texture_px(xy, x0_m=0.0)
    assert np.allclose(road.texture_px_to_ground(uv, x0_m=0.0), xy)
    # pixel centres: x0 = 0 is global column 1000 at 2 mm; its centre is at x = 1 mm
    assert np.allclose(road.ground_to_texture_px([[0.001, 0.499]], x0_m=0.0), [[0.0, 0.0]])


def test_synthetic_crack_is_in_the_mask_and_darker(road):
    crack = road.cracks[0]
    assert crack.parent == -1 and crack.length_m() > 3.0              # a long longitudinal crack
    tex, mask = road.texture(0.0, 4.0)
    gray = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY).astype(float)
    pts = crack.xy_m[(crack.xy_m[:, 0] > 0.05) & (crack.xy_m[:, 0] < 3.95)]
    uv = np.round(road.ground_to_texture_px(pts, x0_m=0.0)).astype(int)
    on = mask[uv[:, 1], uv[:, 0]]
    assert on.mean() > 0.97
    # 8 mm to the side of the crack, the road is clearly brighter than on the crack
    side = np.round(road.ground_to_texture_px(pts + [0.0, 0.008], x0_m=0.0)).astype(int)
    assert gray[uv[:, 1], uv[:, 0]].mean() < gray[side[:, 1], side[:, 0]].mean() - 15


def test_mask_marks_dark_pixels_only(road):
    tex, mask = road.texture(0.0, 3.0)
    gray = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY).astype(float)
    assert 0.002 < mask.mean() < 0.1
    assert gray[mask].mean() < gray[~mask].mean() - 12


def test_crack_widths_within_configured_range(road):
    mains = [c for c in road.cracks if c.parent < 0]
    assert len(mains) == 2 and len(road.cracks) > 2                  # branches exist
    for c in mains:
        assert c.width_mm.max() <= 4.0 + 1e-9 and c.width_mm.min() >= 0.25 - 1e-9


def test_cache_is_bounded(road):
    for k in range(road.n_sections):
        road.section(k)
    assert len(road._cache) <= road.CACHE_SECTIONS


def test_painted_disc_appears_in_texture():
    r = VirtualRoad(small(longitudinal_cracks=0))
    r.paint_disc((1.0, 0.1), 0.01, (255, 0, 255))
    tex, _ = r.texture(0.5, 1.5)
    u, v = r.ground_to_texture_px([[1.0, 0.1]], x0_m=0.5)[0]
    px = tex[int(round(v)), int(round(u))]
    assert px[1] < 60 and px[0] > 200 and px[2] > 200


def test_full_cfd_folder_is_accepted(tmp_path):
    d = tmp_path / "cfd"
    shutil.copytree(SHIPPED_PHOTOS.parent, d)
    r = VirtualRoad(small(photos_dir=d / "images", photo_mm_per_px=1.5))
    assert r.section(2)[0].shape == (500, 500, 3)


def test_bad_input_out_of_range_and_empty(road):
    with pytest.raises(IndexError):
        road.section(road.n_sections)
    with pytest.raises(ValueError):
        road.texture(2.0, 2.0)
    with pytest.raises(ValueError):
        road.texture(50.0, 51.0)


def test_photos_dir_without_photos_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no road photographs"):
        VirtualRoad(small(photos_dir=tmp_path))


def test_photo_without_mask_is_a_config_error(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    shutil.copy(next(SHIPPED_PHOTOS.glob("*.jpg")), tmp_path / "images" / "x.jpg")
    with pytest.raises(ConfigError, match="no crack mask for x.jpg"):
        VirtualRoad(small(photos_dir=tmp_path / "images"))


def test_unreadable_photo_is_a_config_error(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ConfigError, match="bad.jpg is not a readable image"):
        VirtualRoad(small(photos_dir=tmp_path / "images"))
