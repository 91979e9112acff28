"""The detector's input normalisation (vision.photometric): a dark or colour-cast photo is brought to
the training photos' colour balance, exposure and contrast; the targets travel with the model."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import ModelError, VisionError
from vision.detector_calibration import DecodeSettings, file_sha256, load_decode_settings, save_decode_settings, settings_path
from vision.photometric import PhotometricParams, _luma_stats, fit, normalize
from vision.yolo_seg import YoloSegModel

ROOT = Path(__file__).resolve().parent.parent
PHOTOS = sorted((Path(__file__).parent / "data" / "cfd" / "images").glob("*.jpg"))
MODEL = ROOT / "vision" / "models" / "crack-yolov8n-seg.onnx"


def _photo(i: int = 0) -> np.ndarray:
    return cv2.imread(str(PHOTOS[i]), cv2.IMREAD_COLOR)


def _dark(img: np.ndarray) -> np.ndarray:        # an underpass: gamma 1.8, contrast x0.7
    x = (img.astype(np.float32) / 255.0) ** 1.8
    return np.clip(((x - x.mean()) * 0.7 + x.mean()) * 255, 0, 255).astype(np.uint8)


def _cast(img: np.ndarray) -> np.ndarray:        # another lens's warm white balance
    return np.clip(img.astype(np.float32) * np.array([0.8, 1.0, 1.15]), 0, 255).astype(np.uint8)


TARGET = PhotometricParams(median_luma=145.0, std_luma=21.6)


def test_a_dark_photo_is_brought_to_the_targets():
    img = _dark(_photo())
    m0, s0 = _luma_stats(img)
    assert m0 < 110                                   # well outside the training photos' range
    m, s = _luma_stats(normalize(img, TARGET))
    # the gamma acts on each channel, the median is of their weighted sum: close, not exact
    assert abs(m - 145) <= 10 < 145 - m0 and abs(s - 21.6) <= 3


def test_a_colour_cast_is_removed():
    out = normalize(_cast(_photo()), TARGET)
    means = out.reshape(-1, 3).mean(axis=0)
    assert np.ptp(means) < 0.03 * means.mean()       # grey pavement is grey again
    assert np.ptp(_cast(_photo()).reshape(-1, 3).mean(axis=0)) > 0.2 * means.mean()


def test_a_photo_at_the_targets_is_left_nearly_as_it_is():
    img = _photo()
    m, s = _luma_stats(img)
    own = PhotometricParams(median_luma=m, std_luma=s)
    assert np.abs(normalize(img, own).astype(int) - img).mean() < 3.0


def test_corrections_are_bounded_and_a_blank_frame_survives():
    black = np.zeros((40, 60, 3), np.uint8)
    out = normalize(black, TARGET)                    # no division by zero, no NaN
    assert out.dtype == np.uint8 and out.shape == black.shape
    flat = np.full((40, 60, 3), 200, np.uint8)
    assert np.isfinite(normalize(flat, TARGET)).all()


def test_bad_input_and_bad_targets_are_refused():
    with pytest.raises(VisionError):
        normalize(np.zeros((10, 10), np.uint8), TARGET)
    with pytest.raises(VisionError):
        normalize(np.zeros((10, 10, 3), np.float32), TARGET)
    with pytest.raises(VisionError):
        PhotometricParams(median_luma=float("nan"), std_luma=20)
    with pytest.raises(VisionError):
        PhotometricParams.from_dict({"median_luma": 140})
    with pytest.raises(VisionError, match="no photos"):
        fit([])


def test_fit_takes_the_median_over_photos():
    photos = [_photo(i) for i in range(len(PHOTOS))]
    p = fit(photos)
    medians = sorted(_luma_stats(im)[0] for im in photos)
    assert p.median_luma == pytest.approx(float(np.median(medians)))


@pytest.fixture()
def model_copy(tmp_path):
    p = tmp_path / "m.onnx"
    shutil.copy(MODEL, p)
    shutil.copy(settings_path(MODEL), settings_path(p))
    s = load_decode_settings(MODEL)
    s.model_sha256 = file_sha256(p)
    s.photometric = None
    save_decode_settings(p, s)
    return p


def test_the_model_normalizes_its_input_when_its_settings_say_so(model_copy):
    dark = _dark(_photo(1))
    plain = YoloSegModel(model_copy)
    assert plain.photometric is None
    s = load_decode_settings(model_copy)
    s.photometric = TARGET.to_dict()
    save_decode_settings(model_copy, s)
    with YoloSegModel(model_copy) as m:
        assert m.photometric == TARGET
        got = m.predict(dark)
    want = plain.predict(normalize(dark, TARGET))
    assert len(got) == len(want) and all(a.box == b.box and (a.mask == b.mask).all() for a, b in zip(got, want))
    raw = json.loads(settings_path(model_copy).read_text())
    settings_path(model_copy).write_text(json.dumps(raw | {"photometric": {"median_luma": 300, "std_luma": 20}}))
    with pytest.raises(ModelError, match="photometric"):
        YoloSegModel(model_copy)


def test_calibrate_detector_adds_the_targets_and_keeps_the_calibration(model_copy, tmp_path, capsys):
    from tools import calibrate_detector
    data = Path(__file__).parent / "data" / "cfd"
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["013", "025", "043"], "val": ["063"]}))
    before = load_decode_settings(model_copy)
    assert calibrate_detector.main(["--model", str(model_copy), "--data", str(data), "--split", str(split),
                                    "--photometric-only"]) == 0
    after = load_decode_settings(model_copy)
    assert (after.platt_a, after.platt_b, after.mask_threshold) == (before.platt_a, before.platt_b, before.mask_threshold)
    photos = [cv2.imread(str(data / "images" / f"{s}.jpg")) for s in ("013", "025", "043")]
    assert PhotometricParams.from_dict(after.photometric) == fit(photos, clamp=True)     # the default mode
    assert calibrate_detector.main(["--model", str(model_copy), "--data", str(data), "--split", str(split),
                                    "--photometric-only", "--photometric", "off"]) == 0
    assert load_decode_settings(model_copy).photometric is None
    assert "median luma" in capsys.readouterr().out


CLAMP = PhotometricParams(median_luma=145.0, std_luma=21.6, median_luma_range=(110.0, 197.0),
                          std_luma_range=(9.5, 43.5))


def test_clamp_leaves_a_photo_in_the_training_range_alone_and_brings_a_dark_one_to_its_edge():
    img = _photo()
    m, s = _luma_stats(img)
    assert 110 < m < 197 and 9.5 < s < 43.5
    assert np.abs(normalize(img, CLAMP).astype(int) - img).mean() < 3.0      # only the grey-world gains
    dark = _dark(img)
    m1, s1 = _luma_stats(normalize(dark, CLAMP))
    assert 100 <= m1 <= 120 and m1 - _luma_stats(dark)[0] > 20                # up to the range, not the median


def test_clamp_targets_and_their_round_trip():
    assert CLAMP.targets(60.0, 5.0) == (110.0, 9.5)
    assert CLAMP.targets(150.0, 30.0) == (150.0, 30.0)
    assert CLAMP.targets(230.0, 60.0) == (197.0, 43.5)
    assert PhotometricParams.from_dict(CLAMP.to_dict()) == CLAMP
    with pytest.raises(VisionError):
        PhotometricParams(145.0, 21.6, median_luma_range=(200.0, 100.0))
    p = fit([_photo(i) for i in range(len(PHOTOS))], clamp=True)
    assert p.median_luma_range[0] <= p.median_luma <= p.median_luma_range[1]


def test_statistics_are_of_the_road_not_of_a_no_data_fill():
    img = _photo()
    h, w = img.shape[:2]
    window = np.zeros((h, 3 * w, 3), np.uint8)
    window[:, :w] = img
    window[:, w:] = np.median(img.reshape(-1, 3), axis=0).astype(np.uint8)     # the strip's flat fill
    valid = np.zeros(window.shape[:2], bool)
    valid[:, :w] = True
    # the fill would pass for low contrast and have it boosted; measured on the road it is left alone
    alone = normalize(window, CLAMP, valid)[:, :w]
    assert np.abs(alone.astype(int) - normalize(img, CLAMP)).max() <= 1
    assert np.abs(normalize(window, CLAMP)[:, :w].astype(int) - img).mean() > np.abs(alone.astype(int) - img).mean()
    assert normalize(window, CLAMP, np.zeros_like(valid)) is window                # nothing to measure: as it is
    with pytest.raises(VisionError, match="valid mask"):
        normalize(window, CLAMP, valid[:, :w])


def _vignette(img: np.ndarray, fall: float = 0.4) -> np.ndarray:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    return np.clip(img * (1.0 - fall * r2 / 2.0)[..., None], 0, 255).astype(np.uint8)


def test_flatten_takes_out_a_vignette_and_keeps_the_cracks():
    from vision.photometric import flatten
    img = _photo()
    mask = cv2.imread(str(PHOTOS[0]).replace("images", "masks").replace(".jpg", ".png"), cv2.IMREAD_GRAYSCALE) > 127
    vig = _vignette(img)
    h, w = img.shape[:2]
    corner, centre = (slice(0, h // 5), slice(0, w // 5)), (slice(2 * h // 5, 3 * h // 5), slice(2 * w // 5, 3 * w // 5))

    def fall_off(x):       # corner brightness against the centre's, road pixels only
        y = cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).astype(float)
        return y[corner][~mask[corner]].mean() / y[centre][~mask[centre]].mean()

    darkened = fall_off(img) - fall_off(vig)
    assert darkened > 0.15
    # most of the vignette is gone: flattened, the vignetted photo reads nearly as the photo flattened
    # (a blur over an eighth of the side cannot follow the steepest corner fall-off all the way)
    assert abs(fall_off(flatten(vig, 0.125)) - fall_off(flatten(img, 0.125))) < 0.5 * darkened
    y = cv2.cvtColor(flatten(vig, 0.125), cv2.COLOR_BGR2GRAY).astype(float)
    assert y[mask].mean() < y[~mask].mean() - 10                              # cracks still darker than the road


def test_flatten_reads_the_road_only_and_travels_in_the_settings():
    from vision.photometric import flatten
    img = _photo()
    h, w = img.shape[:2]
    window = np.zeros((h, 2 * w, 3), np.uint8)
    window[:, :w] = img
    valid = np.zeros(window.shape[:2], bool)
    valid[:, :w] = True
    out = flatten(window, 0.125, valid)[:, :w]
    # the black no-data beside the road does not darken its edge into a bright halo
    assert abs(float(out[:, -20:].mean()) - float(img[:, -20:].mean())) < 12
    p = PhotometricParams(145.0, 21.6, median_luma_range=(110.0, 197.0), std_luma_range=(9.5, 43.5), flat_sigma_frac=0.125)
    assert PhotometricParams.from_dict(p.to_dict()) == p
    with pytest.raises(VisionError):
        PhotometricParams(145.0, 21.6, flat_sigma_frac=2.0)
