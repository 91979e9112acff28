"""Register a frame: the registration ladder (issue 12), one rung after another until one holds.

    keyframe -> previous -> wide -> dense -> (odometry, the stitcher's own fallback)

1-2. the keypoint match against the keyframe, then against the newest image-placed frame, each
     searched near the odometry's prediction;
3.   a wider odometry-guided search on the lighting-normalised views of the nearest of them;
4.   the dense matcher over the whole overlap (vision.weak_texture), for texture too weak for keypoints.

Each failed rung leaves its reason, which the frame's ``placements.csv`` row carries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from vision.register import Features, Registrar
from vision.weak_texture import DenseParams, register_dense

# the rungs in the order tried; "first" and "skipped" are the other values of placements.csv's rung
RUNGS = ("keyframe", "previous", "wide", "dense", "odometry")
MIN_REGISTER_OVERLAP = 0.2      # below this a frame is not even tried against a reference
WIDE_SEARCH = 3.0               # rung 3: search radius and allowed disagreement, times the normal ones


class Reference(Protocol):
    """A frame the chain stands on (vision.stitch's keyframe, previous or newest frame)."""
    index: int
    odo_m: float
    features: Features


@dataclass
class Rung:
    """The rung that placed a frame: its motion new BEV px -> ``ref`` BEV px and the inlier pairs."""
    name: str
    ref: Reference
    rigid: np.ndarray
    inliers: int
    src: np.ndarray
    dst: np.ndarray


@dataclass
class Climb:
    placed: Rung | None
    tried: list[str] = field(default_factory=list)     # "rung index: reason" of every rung that failed
    last: tuple | None = None                          # (ref index, keypoint registration) last looked at

    @property
    def why(self) -> str:
        return "; ".join(self.tried)


def candidates(keyframe: Reference, previous: Reference | None, newest: Reference, odo_m: float,
               overlap: Callable[[Reference], float]) -> tuple[list[tuple[str, Reference]], Reference]:
    """The frames to register to, best first: the keyframe and the newest image-registered frame
    while they overlap the new frame, and only when neither does (a gap longer than the footprint)
    the newest frame at all; and the nearest of them to ``odo_m`` (rungs 3 and 4)."""
    cands: list[tuple[str, Reference]] = []
    for name, r in (("keyframe", keyframe), ("previous", previous)):
        if r is not None and all(r is not c for _, c in cands) and overlap(r) >= MIN_REGISTER_OVERLAP:
            cands.append((name, r))
    if not cands:
        cands.append(("previous", newest))
    return cands, min((r for _, r in cands), key=lambda r: abs(odo_m - r.odo_m))


def climb(registrar: Registrar, feats: Features | None, cands: list[tuple[str, Reference]], near: Reference,
          predict: Callable[[Reference], np.ndarray], centre_px: tuple[float, float],
          dense_params: DenseParams) -> Climb:
    """Rungs 1-4 for a frame's keypoints ``feats`` (None: no rung can try); ``predict(ref)`` is the
    odometry's motion new BEV px -> ref BEV px."""
    out = Climb(None)
    if feats is None:
        return out
    for name, r in cands:                                     # rungs 1-2: keyframe, previous frame
        reg = registrar.register(feats, r.features, predict(r), centre_px)
        out.last = (r.index, reg)
        if reg.ok:
            out.placed = Rung(name, r, reg.rigid, reg.inliers, reg.src, reg.dst)
            return out
        out.tried.append(f"{name} {r.index}: {reg.reason}")
    # rung 3: wider odometry-guided search on the lighting-normalised views
    reg = registrar.register(registrar.normalised(feats), registrar.normalised(near.features), predict(near),
                             centre_px, widen=WIDE_SEARCH)
    if reg.ok:
        out.last = (near.index, reg)
        out.placed = Rung("wide", near, reg.rigid, reg.inliers, reg.src, reg.dst)
        return out
    out.tried.append(f"wide {near.index}: {reg.reason}")
    dn, do = registrar.dense_view(feats), registrar.dense_view(near.features)
    if dn is not None and do is not None:                     # rung 4: the dense matcher
        d = register_dense(dn, do, predict(near), centre_px, dense_params)
        if d.ok:
            out.placed = Rung("dense", near, d.rigid, len(d.src), d.src, d.dst)
        else:
            out.tried.append(f"dense {near.index}: {d.reason}")
    return out
