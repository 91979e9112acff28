"""How instance masks travel in ``detections.jsonl``: run lengths for the mask, a PNG for the
detector's mask probability.

The probability is stored as 8-bit levels (round(255 p)) in a base64 PNG over the instance's
box; levels below 0.5 are written as 0, since the refinement only asks where the detector is
fairly sure (``morphology.prior_min``, ``protect_min``) and zeros compress to almost nothing.
"""
from __future__ import annotations

import base64

import cv2
import numpy as np

PROBABILITY_FORMAT = "png-u8"
PROBABILITY_FLOOR = 0.5


def rle_encode(mask: np.ndarray) -> list[int]:
    """Row-major run lengths of a bool mask, starting with a (possibly empty) run of False."""
    flat = mask.reshape(-1).astype(bool)
    previous = np.concatenate([[False], flat[:-1]])
    changes = np.flatnonzero(flat != previous)
    return [int(r) for r in np.diff(np.concatenate([[0], changes, [flat.size]]))]


def rle_decode(counts: list[int], shape: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`rle_encode`; ValueError when the runs do not cover ``shape``."""
    if not isinstance(counts, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                                         for v in counts):
        raise ValueError("RLE counts must be a list of non-negative integers")
    total = sum(counts)
    # checked before expanding: a torn or hostile line must not allocate without bound
    if total != shape[0] * shape[1]:
        raise ValueError(f"RLE covers {total} pixels, shape {shape} has {shape[0] * shape[1]}")
    values = np.arange(len(counts)) % 2 == 1
    return np.repeat(values, np.asarray(counts, np.int64)).reshape(shape)


def probability_encode(prob: np.ndarray) -> dict:
    """A JSON-ready record of a float probability crop (see the module doc)."""
    p = np.asarray(prob, np.float32)
    q = np.where(p >= PROBABILITY_FLOOR, np.round(np.clip(p, 0, 1) * 255), 0).astype(np.uint8)
    ok, png = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError("cannot encode the probability crop")
    return {"format": PROBABILITY_FORMAT, "size": [int(q.shape[0]), int(q.shape[1])],
            "data": base64.b64encode(png.tobytes()).decode("ascii")}


def probability_decode(rec: dict, shape: tuple[int, int]) -> np.ndarray:
    """Float32 probability crop of ``shape`` from :func:`probability_encode`'s record; ValueError
    when it is not one or does not fit."""
    if not isinstance(rec, dict) or rec.get("format") != PROBABILITY_FORMAT:
        raise ValueError(f"probability is not in the {PROBABILITY_FORMAT} format")
    try:
        raw = base64.b64decode(rec["data"], validate=True)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"probability data unreadable: {e}") from e
    q = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if q is None or q.ndim != 2 or q.dtype != np.uint8:
        raise ValueError("probability data is not an 8-bit grey PNG")
    if q.shape != tuple(shape) or list(rec.get("size", q.shape)) != list(q.shape):
        raise ValueError(f"probability is {q.shape} (record says {rec.get('size')}), the box is {tuple(shape)}")
    return q.astype(np.float32) / 255.0
