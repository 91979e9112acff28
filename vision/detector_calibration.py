"""Decode settings that belong to one trained detector: score calibration and mask threshold.

A YOLOv8 score is whatever its training made of it: ours, trained from scratch on 72 photos
with no pretrained weights, never exceeds ~0.3 even on obvious cracks, while the method's
aggregation keeps instances of confidence >= 0.3. So the raw score is *calibrated* (Platt
scaling, ``p = sigmoid(a * logit(s) + b)``) on the training split against the labels: ``p``
estimates the probability that an instance is a real crack (most of its mask within 2 px of a
labelled crack). The floor of 0.3 is then applied to ``p``, which means the same thing for
every model. The mask threshold (sigmoid of coefficients @ prototypes) is chosen on the
training split too: the prototypes are 4x coarser than the image, so at 0.5 the masks come out
wider than CFD's 1-3 px cracks.

The settings live beside the model as ``<model>.decode.json`` with the model file's sha256, so
they can never be applied to another model by mistake.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from core.errors import ModelError, VisionError


@dataclass
class DecodeSettings:
    model_sha256: str
    mask_threshold: float = 0.5
    platt_a: float = 1.0          # p = sigmoid(a * logit(s) + b); (1, 0) = no change
    platt_b: float = 0.0
    fitted_on: dict = field(default_factory=dict)   # what the fit saw, for the model card
    # the training photos' colour, exposure and contrast targets (vision.photometric); None = off
    photometric: dict | None = None
    # a decode that can afford several passes sees the photo at each of these scales and
    # thresholds the passes' mean mask probability at scales_mask_threshold, fitted for them
    # (vision.multiscale); one pass (the on-board detector) keeps mask_threshold
    scales: list[float] = field(default_factory=lambda: [1.0])
    scales_mask_threshold: float | None = None

    def calibrate(self, scores: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(scores, np.float64), 1e-6, 1 - 1e-6)
        z = self.platt_a * np.log(s / (1 - s)) + self.platt_b
        return (0.5 * (1 + np.tanh(0.5 * z))).astype(np.float32)

    def raw_score_for(self, p: float) -> float:
        """The raw score whose calibrated value is ``p`` (a > 0)."""
        z = (np.log(p / (1 - p)) - self.platt_b) / self.platt_a
        return float(1.0 / (1.0 + np.exp(-z)))


def settings_path(model_path: str | Path) -> Path:
    p = Path(model_path)
    return p.with_name(p.stem + ".decode.json")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_decode_settings(model_path: str | Path) -> DecodeSettings | None:
    """The settings beside ``model_path``; None when there are none; ModelError when they are
    unreadable or belong to another model file."""
    p = settings_path(model_path)
    if not p.exists():
        return None
    try:
        raw = json.loads(p.read_text())
        s = DecodeSettings(**raw)
        if not (0.0 < s.mask_threshold < 1.0) or s.platt_a <= 0:
            raise ValueError(f"mask_threshold {s.mask_threshold} must be in (0, 1), platt_a {s.platt_a} > 0")
        if s.photometric is not None:
            from vision.photometric import PhotometricParams
            PhotometricParams.from_dict(s.photometric)
        from vision.multiscale import check_scales
        s.scales = list(check_scales(s.scales))
        if s.scales_mask_threshold is not None and not (0.0 < s.scales_mask_threshold < 1.0):
            raise ValueError(f"scales_mask_threshold {s.scales_mask_threshold} must be in (0, 1)")
    except (OSError, ValueError, TypeError, VisionError) as e:
        raise ModelError(f"{p}: unreadable decode settings: {e}") from e
    actual = file_sha256(model_path)
    if s.model_sha256 != actual:
        raise ModelError(f"{p}: made for a model with sha256 {s.model_sha256[:12]}..., but "
                         f"{Path(model_path).name} has {actual[:12]}...; re-run tools/calibrate_detector.py")
    return s


def save_decode_settings(model_path: str | Path, s: DecodeSettings) -> Path:
    from core.fileio import write_atomic
    p = settings_path(model_path)
    write_atomic(p, json.dumps(asdict(s), indent=1) + "\n")
    return p


def fit_platt(scores: np.ndarray, labels: np.ndarray, iters: int = 100) -> tuple[float, float]:
    """Logistic regression of ``labels`` (0/1) on logit(scores) by Newton's method, with Platt's
    smoothed targets so a perfectly separable set does not run to infinity."""
    s = np.clip(np.asarray(scores, np.float64), 1e-6, 1 - 1e-6)
    y = np.asarray(labels, np.float64)
    if len(s) < 2 or y.min() == y.max():
        raise ModelError(f"cannot calibrate on {len(s)} instances of one kind only")
    n_pos, n_neg = y.sum(), len(y) - y.sum()
    t = np.where(y > 0, (n_pos + 1) / (n_pos + 2), 1 / (n_neg + 2))
    x = np.log(s / (1 - s))

    def nll(a: float, b: float) -> float:
        z = a * x + b
        return float((np.logaddexp(0, z) - t * z).sum())

    a, b = 1.0, 0.0
    for _ in range(iters):
        p = 0.5 * (1 + np.tanh(0.5 * (a * x + b)))      # sigmoid without overflow
        g = np.array([((p - t) * x).sum(), (p - t).sum()])
        w = p * (1 - p) + 1e-12
        hess = np.array([[(w * x * x).sum(), (w * x).sum()], [(w * x).sum(), w.sum()]])
        step = np.linalg.solve(hess + 1e-9 * np.eye(2), g)
        f0, k = nll(a, b), 1.0
        while k > 1e-4 and nll(a - k * step[0], b - k * step[1]) > f0:   # damped: never uphill
            k /= 2
        a, b = a - k * step[0], b - k * step[1]
        if np.abs(k * step).max() < 1e-9:
            break
    if a <= 0:
        raise ModelError(f"calibration found scores anti-correlated with cracks (a = {a:.3f}); "
                         "the model is not usable")
    return float(a), float(b)
