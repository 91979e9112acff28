"""Survey settings of rover-hfr: the crack rule, classes, lane bands and sections (YAML, validated).

Defaults are documented per key (docs/hfr.md, "Survey"). ``rover-hfr --survey FILE`` reads a
file of this shape; ``--lane-offset-m`` and ``--section-length-m`` set the per-run values.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from core.configschema import from_dict, load, opt
from core.errors import ConfigError


@dataclass
class CrackRule:
    join_gap_mm: float = opt(25.0, min=0.0, max=500.0, help="crack pixels this close are one crack (AASHTO R 85 practice: 25 mm)")
    min_length_mm: float = opt(25.0, min=0.0, max=10000.0, help="a crack is at least this long; shorter pieces are listed apart, not counted")
    min_width_mm: float = opt(1.0, min=0.0, max=100.0, help="a crack is at least this wide (mean); narrower ones are listed apart, not counted")
    specks_apart: bool = opt(True, help="a detection the rover is unsure of (shorter than speck_mm and less confident than "
                                        "speck_confidence: mostly road texture) is listed apart, not counted")
    faint_mm: float = opt(250.0, min=0.0, max=10000.0, help="a piece shorter than this (its own pixels) and less confident "
                          "than faint_confidence is listed apart, not counted (on simulated roads mostly repair scars "
                          "and texture: bench/RESULTS.md, Survey, session 9); 0 = off")
    faint_confidence: float = opt(0.45, min=0.0, max=1.0, help="see faint_mm")


@dataclass
class LaneBand:
    zone: str = opt(help="zone name")
    from_m: float = opt(help="right edge of the band, m left of the lane centre (right of centre: negative)")
    to_m: float = opt(help="left edge of the band, m left of the lane centre")


def _default_bands() -> list[LaneBand]:
    # a 3.6 m lane with 0.75 m wheel paths centred 0.825 m either side of its centre
    return [LaneBand("right_wheel_path", -1.2, -0.45), LaneBand("between", -0.45, 0.45),
            LaneBand("left_wheel_path", 0.45, 1.2)]


@dataclass
class LaneConfig:
    vehicle_offset_m: float = opt(0.0, min=-20.0, max=20.0,
                                  help="the vehicle's path, m left of the lane centre (set per run)")
    bands: list[LaneBand] = opt(default_factory=_default_bands,
                                help="contiguous lateral bands across the lane, right to left, no overlap, no gap")
    outside_zone: str = opt("outside", help="zone of a crack beyond every band")


@dataclass
class SurveyConfig:
    crack_rule: CrackRule = field(default_factory=CrackRule)
    orientation_tolerance_deg: float = opt(20.0, min=0.0, max=45.0,
                                           help="longitudinal within this of the direction of travel, transverse within this of across (AASHTO R 85)")
    severity_mm: tuple[float, float] = opt((10.0, 75.0), help="ASTM D6433 L&T cracking: L below the first, H above the second (mm)")
    width_bands_mm: list[float] = opt(default_factory=lambda: [3.0, 6.0, 10.0],
                                      help="limits of the sealing width bands, mm, increasing")
    section_length_m: Optional[float] = opt(None, min=0.0, max=100000.0,
                                            help="section length, m (default 10, or the whole run when shorter)")
    lane: LaneConfig = field(default_factory=LaneConfig)

    def validate(self) -> None:
        lo, hi = self.severity_mm
        if not 0 < lo < hi:
            raise ConfigError(f"key 'severity_mm': {list(self.severity_mm)} must be two increasing widths above 0")
        w = self.width_bands_mm
        if not w or any(b <= 0 for b in w) or any(b >= c for b, c in zip(w, w[1:])):
            raise ConfigError(f"key 'width_bands_mm': {w} must be increasing widths above 0")
        if self.section_length_m is not None and self.section_length_m <= 0:
            raise ConfigError(f"key 'section_length_m': {self.section_length_m} must be above 0")
        bands = self.lane.bands
        if not bands:
            raise ConfigError("key 'lane.bands': at least one band is needed")
        names = [b.zone for b in bands] + [self.lane.outside_zone]
        if len(set(names)) != len(names):
            raise ConfigError(f"key 'lane.bands': zone names must be unique (with lane.outside_zone): {names}")
        for i, b in enumerate(bands):
            if not b.from_m < b.to_m:
                raise ConfigError(f"key 'lane.bands[{i}]': from_m {b.from_m} must be below to_m {b.to_m}")
        for i, (a, b) in enumerate(zip(bands, bands[1:])):
            if b.from_m < a.to_m - 1e-9:
                raise ConfigError(f"key 'lane.bands[{i + 1}]': {b.zone} ({b.from_m} m) overlaps {a.zone} (to {a.to_m} m); "
                                  "bands go right to left without overlap")
            if b.from_m > a.to_m + 1e-9:
                raise ConfigError(f"key 'lane.bands[{i + 1}]': a gap between {a.zone} (to {a.to_m} m) and "
                                  f"{b.zone} (from {b.from_m} m); bands must be contiguous")

    def width_band_names(self) -> list[str]:
        w = [f"{v:g}" for v in self.width_bands_mm]
        return [f"<{w[0]}"] + [f"{a}-{b}" for a, b in zip(w, w[1:])] + [f">{w[-1]}"]


def load_survey_config(path: str | Path | None = None, overrides: dict | None = None) -> SurveyConfig:
    """Defaults, or the file ``path``; ``overrides`` (a nested mapping) on top. ConfigError names key and file."""
    from core.configschema import load_yaml
    data = load_yaml(path) if path is not None else {}
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    for k, v in (overrides or {}).items():
        if isinstance(v, dict):
            data[k] = {**(data.get(k) or {}), **v}
        else:
            data[k] = v
    return from_dict(SurveyConfig, data, source=str(path) if path is not None else None)


__all__ = ["CrackRule", "LaneBand", "LaneConfig", "SurveyConfig", "load_survey_config", "load"]
