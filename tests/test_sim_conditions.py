"""Simulated capture conditions (issue 12): each effect shows in the rendered bundle and its truth."""
import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.sim.conditions import Conditions, lane_change_heading, stop_schedule, table
from core.config import RoverConfig
from core.errors import ConfigError

COND = Conditions("combined", fps=10.0, speed_mps=0.5, stops=((0.3, 0.5),), exposure_steps=((0.9, 0.5),),
                  low_texture=((0.6, 0.85),), lane_change=(0.2, 1.0, 0.05), vibration_scale=2.0)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = 5.0
    return Path(render_bundle(cfg, tmp_path_factory.mktemp("cond"), 1.4, conditions=COND))


def _truth(bundle):
    with (bundle / "sim" / "frames.csv").open() as fh:
        return list(csv.DictReader(fh))


def _gray(bundle, k):
    return cv2.imread(str(bundle / "frames" / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32)


def test_stop_lane_change_and_vibration_in_the_truth(bundle):
    rows = _truth(bundle)
    speed = np.array([float(r["speed_mps"]) for r in rows])
    dist = np.array([float(r["distance_m"]) for r in rows])
    standing = (speed == 0) & (dist > 0.25)
    assert 4 <= standing.sum() <= 8                            # 0.5 s standing at 10 fps
    assert abs(dist[standing].mean() - (0.3 + 0.5 ** 2 / (2 * 0.5))) < 0.02     # braking starts at 0.3 m
    y = np.array([float(r["y_m"]) for r in rows])
    assert y[dist < 0.2].max() < 0.01 and y[dist > 1.25].min() > 0.04    # 5 cm lane change done
    pitch = np.array([float(r["pitch_deg"]) for r in rows])
    assert np.abs(pitch - 30.0).max() > 0.3                    # vibration x2: beyond the default 0.3 deg


def test_exposure_step_and_low_texture_in_the_frames(bundle):
    rows = _truth(bundle)
    dist = np.array([float(r["distance_m"]) for r in rows])
    before = int(np.flatnonzero(dist < 0.85)[-1])
    after = int(np.flatnonzero(dist > 0.95)[0])
    ratio = _gray(bundle, after).mean() / _gray(bundle, before).mean()
    assert 0.4 < ratio < 0.6
    # image rows 150-250 see the ground ~0.45 m ahead: from 0.25 m that is inside the smooth stretch
    def contrast(k):
        g = _gray(bundle, k)[150:250, 200:600]
        return float((g - cv2.blur(g, (31, 31))).std())
    smooth = int(np.argmin(np.abs(dist - 0.25)))
    assert contrast(smooth) < 0.6 * contrast(0)


def test_wet_patches_darken_part_of_the_view(tmp_path):
    from drivers.sim.offline import render_bundle
    cfg = RoverConfig()
    cfg.sim.road.length_m = 6.0
    b = render_bundle(cfg, tmp_path / "wet", 2.0, conditions=Conditions("wet", wet_patches=True))
    g = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((b / "frames").glob("*.jpg"))[::4]]
    # some frames hold a patch: a large blob at half the brightness next to dry road
    dark = [float((cv2.blur(im, (51, 51))[100:500, 100:700] < 0.7 * np.median(im)).mean()) for im in g]
    assert max(dark) > 0.05 and min(dark) < 0.01


def test_table_rows_and_bad_conditions():
    rows = table(30)
    assert {c.name for c in rows} >= {"fps4", "fps6", "fps10", "fps15", "slow0.2_stops", "fast1.0_stops", "shadows",
                                      "exposure_steps", "low_texture", "wet_patches", "lane_change", "vibration_x2"}
    with pytest.raises(ConfigError, match="fps"):
        Conditions("x", fps=0.1).apply_to(RoverConfig())
    with pytest.raises(ConfigError, match="exposure"):
        Conditions("x", exposure_steps=((1.0, 0.0),)).apply_to(RoverConfig())
    h = lane_change_heading(np.array([0.0, 1.5, 3.0]), (1.0, 1.0, 0.5))
    assert h[0] == 0 and h[2] == 0 and h[1] == pytest.approx(np.arctan(0.75))
    cmd = stop_schedule(Conditions("s", speed_mps=0.5, stops=((1.0, 2.0),)), accel_mps2=0.5)
    assert cmd(0.5, 0) == 0.5 and cmd(1.0, 10**9) == 0.0 and cmd(1.01, 3 * 10**9) == 0.0
    assert cmd(1.01, 4 * 10**9 + 1) == 0.5                     # 1 s braking + 2 s standing, then on
