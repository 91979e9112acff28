"""`rover bundle check`: everything that must hold of a bundle, read from its files alone.

Above core's bundle format (core.bundle) because the check also loads the camera model
(vision.camera_model): a model of another size than the frames places every pixel wrongly.
"""
from __future__ import annotations

from pathlib import Path

from core.bundle import (FORMAT_NAME, FORMAT_VERSION, MANIFEST, BundleReader, FrameRecord, content_files,
                         sha256_file)
from core.errors import BundleError
from core.safepath import links_under
from vision.camera_model import CameraModel


def check_bundle(path: str | Path) -> list[str]:
    """Problems found in a bundle (empty list = sound)."""
    root = Path(path)
    problems: list[str] = []
    try:
        rd = BundleReader(root)
        frames = rd.frames()
        rd.speed()
        CameraModel.load(rd.camera_yaml)
        rd.events()
        rd.pose()
    except BundleError as e:
        return [str(e)]
    links = links_under(root)
    if links:
        return [f"{p}: a symbolic link; a bundle holds regular files only" for p in links]
    problems += _camera_size_problems(rd, frames)
    for rec in frames:
        if not rd.frame_path(rec).is_file():
            problems.append(f"{rd.frame_path(rec)}: listed in frames.csv but missing")
    leftovers = [p for p in root.rglob("*") if p.is_file() and (p.name.endswith(".tmp") or ".tmp." in p.name)]
    problems += [f"{p}: temporary file left behind" for p in leftovers]
    man = rd.manifest()
    if man is None:
        problems.append(f"{root / MANIFEST}: missing (run `rover bundle repair`)")
        return problems
    if man.get("format") != FORMAT_NAME or not isinstance(man.get("version"), int):
        problems.append(f"{root / MANIFEST}: not a {FORMAT_NAME} manifest")
        return problems
    if man["version"] > FORMAT_VERSION:
        problems.append(f"{root / MANIFEST}: version {man['version']} is newer than this software ({FORMAT_VERSION})")
    listed = man.get("files", {})
    actual = {str(p.relative_to(root)) for p in content_files(root)}
    for rel in sorted(set(listed) - actual):
        problems.append(f"{root / rel}: in manifest but missing")
    for rel in sorted(actual - set(listed)):
        problems.append(f"{root / rel}: not in manifest")
    for rel in sorted(set(listed) & actual):
        if sha256_file(root / rel) != listed[rel].get("sha256"):
            problems.append(f"{root / rel}: sha256 differs from manifest")
    return problems


def _camera_size_problems(rd: BundleReader, frames: list[FrameRecord]) -> list[str]:
    """camera.yaml must describe the frames: a model of another size places every pixel wrongly."""
    if not frames or not rd.frame_path(frames[0]).is_file():
        return []
    try:
        cam = CameraModel.load(rd.camera_yaml)
        img = rd.read_image(frames[0])
    except BundleError as e:
        return [str(e)]
    w, h = getattr(cam, "width", None), getattr(cam, "height", None)
    if (w, h) != (img.shape[1], img.shape[0]):
        return [f"{rd.path / 'camera.yaml'}: model is {w}x{h} px but {rd.frame_path(frames[0])} "
                f"is {img.shape[1]}x{img.shape[0]} px"]
    return []
