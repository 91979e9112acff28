"""tools/calibrate_hfr: grid search on the training split only, result loadable and used."""
import json

import cv2
import numpy as np
import pytest

from core.errors import ConfigError
from tools import calibrate_hfr as C
from vision.hfr.refine import load_hfr_config

from hfr_synth import scene


def _dataset(root, n_train=2):
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    names = []
    for i in range(n_train):
        img, truth = scene(seed=i)
        cv2.imwrite(str(root / "images" / f"t{i}.png"), img)
        cv2.imwrite(str(root / "masks" / f"t{i}.png"), truth.astype(np.uint8) * 255)
        names.append(f"t{i}.png")
    # a held-back image that must never be read: it is not even a PNG
    (root / "images" / "v0.png").write_bytes(b"not an image")
    (root / "split.json").write_text(json.dumps({"train": names, "val": ["v0.png"]}))
    return root


def test_calibration_writes_a_loadable_config_from_training_images_only(tmp_path):
    data = _dataset(tmp_path / "d")
    out = tmp_path / "cal.yaml"
    rc = C.main(["--data", str(data), "--split", str(data / "split.json"), "--seeds", "coarse-truth",
                 "--k1", "0.3,0.5", "--k2", "0.45,0.7", "--out", str(out)])
    assert rc == 0
    text = out.read_text()
    assert "training_images: {'d': 2}" in text and "seeds: coarse-truth" in text
    cfg = load_hfr_config(out)
    assert (cfg.morphology.k1, cfg.morphology.k2) in {(0.3, 0.45), (0.3, 0.7), (0.5, 0.7)}
    assert "train_f1:" in text


def test_calibration_grid_prefers_the_better_thresholds(tmp_path):
    data = _dataset(tmp_path / "d", n_train=1)
    base = load_hfr_config(None)
    best, scores = C.calibrate(data, ["t0"], "coarse-truth", base, [0.05, 0.4], [0.5], log=lambda m: None)
    assert 0 < scores["f1"] <= 1 and scores["f1_tol2"] >= scores["f1"]
    with pytest.raises(ConfigError, match="empty"):
        C.calibrate(data, ["t0"], "coarse-truth", base, [0.9], [0.5], log=lambda m: None)


def test_calibration_bad_input(tmp_path, capsys):
    assert C.main(["--split", str(tmp_path / "none.json"), "--seeds", "coarse-truth"]) == 1
    assert "no such split file" in capsys.readouterr().err
    (tmp_path / "s.json").write_text(json.dumps({"val": ["a"]}))
    assert C.main(["--split", str(tmp_path / "s.json"), "--seeds", "coarse-truth"]) == 1
    assert "train must be a list of photo stems" in capsys.readouterr().err
    (tmp_path / "s.json").write_text(json.dumps({"train": ["zz"], "val": []}))
    assert C.main(["--split", str(tmp_path / "s.json"), "--data", str(tmp_path), "--seeds", "coarse-truth"]) == 1
    assert "no image named zz" in capsys.readouterr().err
    data = _dataset(tmp_path / "d")
    assert C.main(["--data", str(data), "--split", str(data / "split.json"), "--seeds", "coarse-truth",
                   "--k1", "x"]) == 1
    assert "bad number list" in capsys.readouterr().err


def test_calibration_grids_growth_and_the_boundary_snap(tmp_path):
    data = _dataset(tmp_path / "d")
    out = tmp_path / "cal.yaml"
    logs = []
    base = load_hfr_config(None)
    best, scores = C.calibrate(data, ["t0", "t1"], "coarse-truth", base, [0.3], [0.5], log=logs.append,
                               grow_grid=[0, 40], snap_grid=[None, 0.3])
    assert len([m for m in logs if m.startswith("k1")]) == 4
    assert any("grow 0 snap 0.3" in m for m in logs) and any("grow 40 snap off" in m for m in logs)
    assert best.morphology.grow_steps in (0, 40)
    band = max(1, base.boundary.band_px)         # a snap keeps the base file's band (at least 1 px)
    assert (best.boundary.band_px, best.boundary.psi_min) in {(0, base.boundary.psi_min), (band, 0.3)}
    rc = C.main(["--data", str(data), "--split", str(data / "split.json"), "--seeds", "coarse-truth",
                 "--k1", "0.3", "--k2", "0.5", "--grow-steps", "0", "--snap", "0.4", "--out", str(out)])
    assert rc == 0
    cfg = load_hfr_config(out)
    assert cfg.morphology.grow_steps == 0 and cfg.boundary.band_px == band and cfg.boundary.psi_min == 0.4
    assert "grid_snap: '0.4'" in out.read_text() or "grid_snap: 0.4" in out.read_text()


def test_the_width_term_costs_each_dataset_its_width_error(tmp_path):
    # one grid point, scored with and without the width term: the objective falls by exactly the
    # weight times the set's |width error|, and the error is the one vision.scoring reports
    from vision.scoring import MeanWidth
    data = _dataset(tmp_path / "d", n_train=2)
    base = load_hfr_config(None)
    _, plain = C.calibrate(data, ["t0", "t1"], "coarse-truth", base, [0.3], [0.5], log=lambda m: None)
    _, weighed = C.calibrate(data, ["t0", "t1"], "coarse-truth", base, [0.3], [0.5], log=lambda m: None, width_weight=0.5)
    err = plain["width_error_d"]
    assert err != 0.0 and weighed["width_error_d"] == err
    assert weighed["objective"] == pytest.approx(plain["objective"] - 0.5 * abs(err), abs=2e-4)
    line = np.zeros((40, 120), bool)
    line[18:21, 10:110] = True                     # 3 px wide, 100 px long
    w, t = MeanWidth(), MeanWidth()
    w.add(line)
    t.add(line[:, :] | np.roll(line, 3, axis=0))   # the same line drawn 6 px wide
    assert w.error(t) == pytest.approx(-0.5, abs=0.05)
    with pytest.raises(ConfigError, match="width weight"):
        C.calibrate(data, ["t0"], "coarse-truth", base, [0.3], [0.5], log=lambda m: None, width_weight=-1.0)


def test_the_tool_writes_the_width_term_into_the_file(tmp_path):
    data = _dataset(tmp_path / "d", n_train=1)
    out = tmp_path / "cal.yaml"
    assert C.main(["--data", str(data), "--split", str(data / "split.json"), "--seeds", "coarse-truth",
                   "--k1", "0.3", "--k2", "0.5", "--width-weight", "0.5", "--out", str(out)]) == 0
    text = out.read_text()
    assert "less 0.5 x |width error| per dataset" in text and "train_width_error_d:" in text
    load_hfr_config(out)
