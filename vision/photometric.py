"""Normalize: bring a photo's colour balance, exposure and contrast to what the detector was trained on.

A detector trained on two cameras' photos still reads a dark underpass or another lens's colour
cast as a new kind of texture and raises false cracks there (the camera proxies of
``bench.bench_domain``: exact F1 0.51 in a dark underpass and 0.42 under a colour cast, 0.62 as
shot). Three per-image corrections, each one number measured on the image itself, undo most of it:

1. white balance, grey-world: each channel scaled to the mean of the three channel means
   (pavement is grey), the gains within ``[1 / max_gain, max_gain]``;
2. exposure: a gamma that takes the median luma to the training photos' median;
3. contrast: luma spread (standard deviation) scaled to the training photos' median spread,
   around the median, by a factor within ``contrast_range``.

The targets are measured on the training photos of ``models/split.json`` (:func:`fit`) and kept in
the model's decode settings, since they describe what that model saw. All three are applied as
one 256-entry table per channel, so a frame costs a histogram and a table lookup.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from core.errors import VisionError
from vision.scoring import read_image


@dataclass(frozen=True)
class PhotometricParams:
    median_luma: float                       # the training photos' median of per-photo median luma
    std_luma: float                          # ... and of per-photo luma standard deviation
    max_gain: float = 1.5                    # white-balance gains within [1 / max_gain, max_gain]
    gamma_range: tuple[float, float] = (0.5, 2.0)
    contrast_range: tuple[float, float] = (0.8, 1.6)
    # with these (the training photos' 5th-95th percentiles), exposure and contrast are only
    # brought INTO the range: a photo like the training photos is left as it is
    median_luma_range: tuple[float, float] | None = None
    std_luma_range: tuple[float, float] | None = None
    # > 0: first flatten the illumination (vignetting, a lamp's fall-off) by dividing by the luma
    # blurred with this sigma, as a share of the image's longer side; 0 = off
    flat_sigma_frac: float = 0.0

    def __post_init__(self) -> None:
        ranges = [r for r in (self.median_luma_range, self.std_luma_range) if r is not None]
        if not (0 < self.median_luma < 255 and 0 < self.std_luma < 128 and self.max_gain >= 1
                and 0 < self.gamma_range[0] <= self.gamma_range[1] and 0 < self.contrast_range[0] <= self.contrast_range[1]
                and all(len(r) == 2 and 0 < r[0] <= r[1] < 255 for r in ranges) and 0 <= self.flat_sigma_frac <= 1):
            raise VisionError(f"photometric targets out of range: {self}")

    @classmethod
    def from_dict(cls, d: dict) -> "PhotometricParams":
        def pair(key: str, default):
            v = d.get(key, default)
            return None if v is None else tuple(float(x) for x in v)
        try:
            return cls(float(d["median_luma"]), float(d["std_luma"]), float(d.get("max_gain", 1.5)),
                       pair("gamma_range", (0.5, 2.0)), pair("contrast_range", (0.8, 1.6)),
                       pair("median_luma_range", None), pair("std_luma_range", None),
                       float(d.get("flat_sigma_frac", 0.0)))
        except (KeyError, TypeError, ValueError) as e:
            raise VisionError(f"photometric settings need median_luma and std_luma: {e}") from e

    def targets(self, median: float, std: float) -> tuple[float, float]:
        """The median luma and spread a photo of ``median`` and ``std`` is brought to."""
        m = self.median_luma if self.median_luma_range is None else float(np.clip(median, *self.median_luma_range))
        s = self.std_luma if self.std_luma_range is None else float(np.clip(std, *self.std_luma_range))
        return m, s

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


_LEVELS = np.arange(256, dtype=np.float64)


def _luma_stats(image_bgr: np.ndarray, valid: np.ndarray | None = None) -> tuple[float, float]:
    """Median and standard deviation of the luma (of the ``valid`` pixels), from its histogram
    (exact for uint8)."""
    luma = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    hist = np.bincount(luma.ravel() if valid is None else luma[valid], minlength=256).astype(np.float64)
    n = hist.sum()
    median = float(np.searchsorted(np.cumsum(hist), n / 2.0))
    mean = float(hist @ _LEVELS / n)
    std = float(np.sqrt(max(hist @ (_LEVELS - mean) ** 2 / n, 0.0)))
    return median, std


def _apply(image_bgr: np.ndarray, tables: np.ndarray) -> np.ndarray:
    """Per-channel 256-entry tables (3 x 256, float) applied to a BGR uint8 image."""
    lut = np.clip(np.rint(tables), 0, 255).astype(np.uint8).T.reshape(256, 1, 3)
    return cv2.LUT(image_bgr, lut)


# fewer road pixels than this share of a window say too little about its exposure: left as it is
MIN_VALID_SHARE = 0.05


def normalize(image_bgr: np.ndarray, params: PhotometricParams, valid: np.ndarray | None = None) -> np.ndarray:
    """A copy of the H x W x 3 uint8 BGR ``image_bgr`` with its white balance, exposure and
    contrast brought to ``params``' targets, measured on its ``valid`` pixels only (a strip
    window's no-data fill is not road: its flat colour would pass for low contrast)."""
    if image_bgr is None or image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8 \
            or image_bgr.size == 0:
        raise VisionError("normalize needs a non-empty H x W x 3 uint8 BGR image")
    if valid is not None:
        if valid.shape != image_bgr.shape[:2]:
            raise VisionError(f"valid mask {valid.shape} does not match the image {image_bgr.shape[:2]}")
        valid = valid.astype(bool, copy=False)
        if valid.mean() < MIN_VALID_SHARE:
            return image_bgr
        if valid.all():
            valid = None
    if params.flat_sigma_frac > 0:
        image_bgr = flatten(image_bgr, params.flat_sigma_frac, valid)                # 0 illumination
    means = (image_bgr.reshape(-1, 3) if valid is None else image_bgr[valid]).mean(axis=0)
    gains = np.clip(means.mean() / np.maximum(means, 1e-3), 1.0 / params.max_gain, params.max_gain)
    tables = np.clip(gains[:, None] * _LEVELS[None, :], 0, 255)                     # 1 white balance
    m, _ = _luma_stats(_apply(image_bgr, tables), valid)
    m = float(np.clip(m, 1.0, 254.0))
    target_m, _ = params.targets(m, 0.0)
    gamma = float(np.clip(np.log(target_m / 255.0) / np.log(m / 255.0), *params.gamma_range))
    tables = 255.0 * (tables / 255.0) ** gamma                                      # 2 exposure
    m, s = _luma_stats(_apply(image_bgr, tables), valid)
    _, target_s = params.targets(m, s)
    k = float(np.clip(target_s / max(s, 1.0), *params.contrast_range))
    tables = (tables - m) * k + m                                                   # 3 contrast
    return _apply(image_bgr, tables)


def flatten(image_bgr: np.ndarray, sigma_frac: float, valid: np.ndarray | None = None) -> np.ndarray:
    """``image_bgr`` divided by its large-scale luma (a Gaussian of ``sigma_frac`` of the longer
    side, of the ``valid`` pixels only), rescaled to keep the mean: vignetting and uneven light
    out, cracks (far thinner than the blur) kept. The blur runs at 1/8 scale."""
    h, w = image_bgr.shape[:2]
    luma = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    weight = np.ones_like(luma) if valid is None else valid.astype(np.float32)
    small = (max(1, w // 8), max(1, h // 8))
    sigma = max(sigma_frac * max(h, w) / 8.0, 0.5)
    num = cv2.GaussianBlur(cv2.resize(luma * weight, small, interpolation=cv2.INTER_AREA), (0, 0), sigma)
    den = cv2.GaussianBlur(cv2.resize(weight, small, interpolation=cv2.INTER_AREA), (0, 0), sigma)
    background = cv2.resize(num / np.maximum(den, 1e-3), (w, h), interpolation=cv2.INTER_LINEAR)
    level = float(luma[valid].mean()) if valid is not None else float(luma.mean())
    gain = np.clip(level / np.maximum(background, 1.0), 0.5, 2.0)
    return np.clip(image_bgr.astype(np.float32) * gain[..., None], 0, 255).astype(np.uint8)


def fit(images: Iterable[np.ndarray], clamp: bool = False, flat_sigma_frac: float = 0.0) -> PhotometricParams:
    """The targets from training photos: the median over photos of each one's median luma and
    spread; with ``clamp``, also their 5th-95th percentiles, to bring a photo only into that range."""
    medians, stds = [], []
    for img in images:
        m, s = _luma_stats(flatten(img, flat_sigma_frac) if flat_sigma_frac > 0 else img)
        medians.append(m)
        stds.append(s)
    if not medians:
        raise VisionError("no photos to fit the photometric targets on")
    def p5_95(values: list[float]) -> tuple[float, float] | None:
        return tuple(float(v) for v in np.percentile(values, [5, 95])) if clamp else None
    return PhotometricParams(float(np.median(medians)), float(np.median(stds)), median_luma_range=p5_95(medians),
                             std_luma_range=p5_95(stds), flat_sigma_frac=flat_sigma_frac)


def fit_on_files(paths: Iterable[Path], clamp: bool = False, flat_sigma_frac: float = 0.0) -> PhotometricParams:
    return fit((read_image(p, cv2.IMREAD_COLOR) for p in paths), clamp, flat_sigma_frac)
