"""Where a run's seeds come from (stage 1): the bundle's on-board detections, or a detector run
afresh on the strip (the shipped YOLO model, or a variant's base detector).

Split in two so an engine can put each half where it belongs: the detections are read once by
the driver (:func:`load_detections`), a detector is built where the tiles are refined
(:func:`detector_source`, once per worker). A detector's model travels as bytes
(:func:`model_blob`), so workers need no copy of it on their disk.
"""
from __future__ import annotations

import bisect
import tempfile
from pathlib import Path
from typing import Callable

from core.errors import ModelError
from vision.hfr.bundle_seeds import DetectionSeeds, DetectorSeeds, InstanceDetectorSeeds, NoSeeds, SeedSource
from vision.hfr.refine import HfrConfig
from vision.model_files import resolve_model
from vision.refine_variants import VARIANT_PLAN
from vision.segmenters import yolo_detector

DetectorFactory = Callable[[str], Callable]


def default_model() -> Path:
    """The shipped detector model file (ModelError when it is missing)."""
    return resolve_model(None)


def seed_name(variant: str) -> str:
    return VARIANT_PLAN.get(variant, ("yolo", None))[0]


def load_detections(bundle: Path, variant: str, cfg: HfrConfig, notes: list[str],
                    afresh: bool = False) -> DetectionSeeds | None:
    """The bundle's detections when the variant seeds from YOLO and the file has some, else None
    (the reason is noted: the run then detects afresh); ``afresh``: None whatever the file holds
    (a newer detector over an old bundle)."""
    name = seed_name(variant)
    det_path = bundle / "detections.jsonl"
    if name == "yolo" and afresh:
        if det_path.exists():
            notes.append(f"{det_path}: not used (asked to detect afresh); detecting afresh on the strip")
        return None
    if name == "yolo" and det_path.exists():
        src = DetectionSeeds.load(det_path, cfg.seeds)
        if src.skipped_lines:
            notes.append(f"{det_path}: {src.skipped_lines} unreadable line(s) skipped")
        if src.bad_probability_lines:
            notes.append(f"{det_path}: {src.bad_probability_lines} line(s) with an unreadable mask probability "
                         f"(their masks are used, refined without it)")
        if len(src):
            return src
        notes.append(f"{det_path}: no detections in the file; detecting afresh")
    elif name == "yolo":
        notes.append(f"{det_path}: missing; detecting afresh on the strip")
    return None


def detector_source(name: str, cfg: HfrConfig, say: Callable[[str], None], notes: list[str],
                    detector: DetectorFactory | None, model: Path | None = None) -> SeedSource:
    """Seeds computed afresh by the ``name`` detector (``model``: the YOLO file, default the
    shipped one); NoSeeds, noted, when there is no such detector."""
    try:
        if detector is None and name == "yolo":
            path = model or default_model()
            return InstanceDetectorSeeds(yolo_detector(path, cfg.seeds.min_confidence, keep_probability=True),
                                         f"yolo ({path.name}) run afresh by rover-hfr", cfg.seeds)
        if detector is not None:
            fn = detector(name)
        else:
            from vision.refine_variants import base_detector
            fn = base_detector(name)
    except (ModelError, KeyError, ImportError) as e:
        msg = no_detector_note(name, e)
        notes.append(msg)
        say(msg)
        return NoSeeds()
    return DetectorSeeds(fn, f"{name} run afresh by rover-hfr", params=cfg.seeds)


def no_detector_note(name: str, err: Exception) -> str:
    return f"no {name} detector available ({err}); no seeds, so no cracks can be reported"


class DetectionWindows:
    """The detections that reach a window, in file order: the same seeds as ``src`` gives for that
    window, in a few bytes to send with it (the driver holds the whole file)."""

    def __init__(self, src: DetectionSeeds):
        self.src = src
        self._u0 = [i.bbox[0] for i in src.instances]       # instances are sorted by u0
        self._max_w = max((i.bbox[2] - i.bbox[0] for i in src.instances), default=0)

    def __call__(self, u0: int, v0: int, h: int, w: int) -> DetectionSeeds:
        lo = bisect.bisect_left(self._u0, u0 - self._max_w)
        hi = bisect.bisect_right(self._u0, u0 + w)
        near = [i for i in self.src.instances[lo:hi]
                if not (i.bbox[2] <= u0 or i.bbox[3] <= v0 or i.bbox[0] >= u0 + w or i.bbox[1] >= v0 + h)]
        return DetectionSeeds(near, self.src.params, description=self.src.description)


def seed_source(bundle: Path, variant: str, cfg: HfrConfig, say: Callable[[str], None], notes: list[str],
                detector: DetectorFactory | None, model: Path | None = None, afresh: bool = False) -> SeedSource:
    """Both halves in one process (engine: local); ``model``: the YOLO file, default the shipped one;
    ``afresh``: detect even when the bundle holds detections."""
    return (load_detections(bundle, variant, cfg, notes, afresh)
            or detector_source(seed_name(variant), cfg, say, notes, detector, model))


def model_blob(path: Path) -> dict[str, bytes]:
    """The model file and its decode settings, as ``{file name: bytes}``, to ship to workers."""
    from vision.detector_calibration import settings_path
    try:
        return {p.name: p.read_bytes() for p in (path, settings_path(path)) if p.is_file()}
    except OSError as e:
        raise ModelError(f"{path}: unreadable: {e}") from e


class ShippedModel:
    """``model_blob`` written to a private folder on the worker; ``path`` is the model there."""

    def __init__(self, blob: dict[str, bytes], name: str):
        self._dir = tempfile.TemporaryDirectory(prefix="rover-model-")
        for fname, data in blob.items():
            (Path(self._dir.name) / fname).write_bytes(data)
        self.path = Path(self._dir.name) / name

    def close(self) -> None:
        self._dir.cleanup()

    def __enter__(self) -> "ShippedModel":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
