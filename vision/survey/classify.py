"""Classify each crack as an engineer records it: the crack rule, orientation, lane zone,
ASTM D6433 severity for longitudinal and transverse cracking, and a width band for sealing.

* The rule (AASHTO R 85 practice): a crack is at least ``crack_rule.min_length_mm`` long and
  ``crack_rule.min_width_mm`` wide (mean); the rest are listed apart (``counted`` false).
  Joining across gaps of ``crack_rule.join_gap_mm`` happens when the cracks are built
  (vision.hfr.crack_index, its bridging gap).
  A detection the rover is unsure of (a speck: shorter than ``speck_mm`` and less confident than
  ``speck_confidence``, the rover's own rule, vision.crack_measure) is listed apart too
  (``crack_rule.specks_apart``): on a 30 m simulated run 99 of the 141 detections lying off every
  true crack were such specks, 9 of the 71 on one.
* Orientation: the crack's principal direction (its skeleton cells weighted by length) against
  the direction of travel: ``longitudinal`` within ``orientation_tolerance_deg``, ``transverse``
  within it of across, else ``other``.
* Zone: the lateral band (lane frame: the vehicle's path offset by ``lane.vehicle_offset_m``)
  holding most of the crack's length; beyond every band: ``lane.outside_zone``.
* Severity (ASTM D6433, distress 10): L below ``severity_mm[0]`` mean width, M up to
  ``severity_mm[1]``, H above. The standard's other clauses (a filled crack is L whatever its
  width; random cracking around it raises it to M or H) cannot be seen by the rover; the report
  says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from vision.survey.config import SurveyConfig

UNSEEN_CLAUSES = ("ASTM D6433 L&T severity is read from the mean width alone: whether a crack is sealed "
                  "(a filled crack in good condition is L whatever its width) and the random cracking "
                  "around it (which raises it to M or H) cannot be seen by the rover and are not assessed.")


@dataclass
class CrackRecord:
    id: int
    counted: bool
    apart_reason: str               # why it is not counted ('' when counted)
    length_m: float
    mean_width_mm: float
    max_width_mm: float
    chainage_start_m: float
    chainage_end_m: float
    lateral_m: float                # run frame, left of the vehicle's path
    lane_y_m: float                 # left of the lane centre
    angle_deg: float                # principal direction against travel, 0..90
    orientation: str
    zone: str
    severity: str
    width_band: str
    confidence: float
    confirmed: bool
    branches: int
    width_source: str               # 'profile' (sub-pixel, from the image) or 'distance' (pixel mask)
    # (K, 4): chainage m, lateral m, length m, width mm of the crack's skeleton cells
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)), repr=False)


def orientation_of(angle_deg: float, tolerance_deg: float) -> str:
    if angle_deg <= tolerance_deg:
        return "longitudinal"
    if angle_deg >= 90.0 - tolerance_deg:
        return "transverse"
    return "other"


def principal_angle_deg(xy: np.ndarray, weight: np.ndarray) -> float:
    """Angle of the weighted principal axis of points ``xy`` to the x axis, folded to 0..90 deg."""
    w = np.asarray(weight, float)
    if len(xy) < 2 or w.sum() <= 0:
        return float("nan")
    m = (xy * w[:, None]).sum(0) / w.sum()
    d = xy - m
    cxx, cyy, cxy = (w * d[:, 0] ** 2).sum(), (w * d[:, 1] ** 2).sum(), (w * d[:, 0] * d[:, 1]).sum()
    a = 0.5 * math.degrees(math.atan2(2 * cxy, cxx - cyy))
    a = abs(a) % 180.0
    return 180.0 - a if a > 90.0 else a


def severity_of(width_mm: float, cfg: SurveyConfig) -> str:
    lo, hi = cfg.severity_mm
    return "L" if width_mm < lo else ("M" if width_mm <= hi else "H")


def width_band_of(width_mm: float, cfg: SurveyConfig) -> str:
    names = cfg.width_band_names()
    return names[int(np.searchsorted(np.asarray(cfg.width_bands_mm), width_mm, side="right"))]


def zone_of(lane_y_m: np.ndarray, length: np.ndarray, cfg: SurveyConfig) -> str:
    """The zone holding most of the length of points at lane positions ``lane_y_m``."""
    names = [b.zone for b in cfg.lane.bands] + [cfg.lane.outside_zone]
    acc = np.zeros(len(names))
    for y, L in zip(np.atleast_1d(lane_y_m), np.atleast_1d(length)):
        acc[_band_index(float(y), cfg)] += L
    return names[int(np.argmax(acc))] if acc.sum() > 0 else names[_band_index(float(np.mean(lane_y_m)), cfg)]


def _band_index(y: float, cfg: SurveyConfig) -> int:
    for i, b in enumerate(cfg.lane.bands):
        if b.from_m <= y < b.to_m:
            return i
    return len(cfg.lane.bands)


def classify_cracks(cracks: list, to_run: Callable[[np.ndarray], np.ndarray], mm_per_px: float,
                    cfg: SurveyConfig, speck_mm: float = 80.0, speck_confidence: float = 0.6) -> list[CrackRecord]:
    """One record per crack of vision.hfr.crack_index (its ``cells`` and ``profile``), in the run frame."""
    out = []
    rule = cfg.crack_rule
    for c in cracks:
        length_m = c.length_px * mm_per_px / 1000
        w_mean, w_max = c.mean_width_px * mm_per_px, c.max_width_px * mm_per_px
        if len(c.cells):
            xy = to_run(np.asarray(c.cells[:, :2], np.float64))
            lens = c.cells[:, 2] * mm_per_px / 1000
            cells = np.column_stack([xy, lens, c.cells[:, 3] * mm_per_px])
        else:
            xy = to_run(np.array([[c.u_min, 0.0], [c.u_max + 1, 0.0]], np.float64))
            cells = np.column_stack([xy, [length_m / 2] * 2, [w_mean] * 2])
        wsum = cells[:, 2].sum()
        lat = float((cells[:, 1] * cells[:, 2]).sum() / wsum) if wsum > 0 else float(cells[:, 1].mean())
        angle = principal_angle_deg(cells[:, :2], cells[:, 2])
        if not math.isfinite(angle):
            angle = _outline_angle(c, to_run)
        lane_y = cells[:, 1] + cfg.lane.vehicle_offset_m
        reasons = []
        if length_m * 1000 < rule.min_length_mm:
            reasons.append(f"shorter than {rule.min_length_mm:g} mm")
        if w_mean < rule.min_width_mm:
            reasons.append(f"narrower than {rule.min_width_mm:g} mm")
        # the speck rule on the crack's own pixels, as the rover applies it to a detection on board
        # (the gaps it is joined across make a crack longer, not surer)
        pixel_mm = (c.length_px - getattr(c, "gap_px", 0.0)) * mm_per_px
        confirmed = bool(pixel_mm >= speck_mm or c.confidence >= speck_confidence)
        if rule.specks_apart and not confirmed:
            # the rover's speck rule (vision.crack_measure): short and unsure is mostly road texture
            reasons.append(f"speck: shorter than {speck_mm:g} mm and confidence below {speck_confidence:g}")
        elif pixel_mm < rule.faint_mm and c.confidence < rule.faint_confidence:
            reasons.append(f"faint: shorter than {rule.faint_mm:g} mm and confidence below {rule.faint_confidence:g}")
        ends = to_run(np.array([[c.u_min, 0.0], [c.u_max + 1, 0.0]], np.float64))
        out.append(CrackRecord(
            c.id, not reasons, "; ".join(reasons), round(length_m, 4), round(w_mean, 3), round(w_max, 3),
            round(float(ends[0, 0]), 4), round(float(ends[1, 0]), 4), round(lat, 4),
            round(lat + cfg.lane.vehicle_offset_m, 4), round(angle, 1),
            orientation_of(angle, cfg.orientation_tolerance_deg), zone_of(lane_y, cells[:, 2], cfg),
            severity_of(w_mean, cfg), width_band_of(w_mean, cfg), round(float(c.confidence), 3),
            confirmed, int(c.branches),
            "profile" if getattr(c, "depth", 0.0) > 0 else "distance", cells))
    return out


def _outline_angle(c, to_run) -> float:
    import cv2
    pts = [o for o in c.outlines if len(o)]
    if not pts:
        return 0.0
    xy = to_run(np.concatenate(pts).astype(np.float64)).astype(np.float32)
    (_, _), (w, h), a = cv2.minAreaRect(xy)
    a = a if w >= h else a + 90.0
    a = abs(a) % 180.0
    return float(180.0 - a if a > 90.0 else a)
