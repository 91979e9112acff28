"""Reading session bundles and their manifest (format in docs/bundle.md).

Every reader accepts a *minimal* bundle, one with only ``frames/``, ``frames.csv``,
``speed.csv`` and ``camera.yaml``, as another program could write it. Problems are
:class:`~core.errors.BundleError` naming the file (and line).
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from core.errors import BundleError
from core.fileio import write_atomic
from core.safepath import check_inside, read_in

FORMAT_NAME = "rover-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# Files that describe the bundle's delivery rather than its content: never hashed.
UNHASHED = {MANIFEST, "upload.json"}
# Top-level folders the backend derives from the recorded content (rover-hfr's results): they are
# rewritten on every refinement, so the manifest, which seals what the rover recorded, leaves them out.
DERIVED = {"hfr"}
REQUIRED = ("frames.csv", "speed.csv", "camera.yaml")


@dataclass(frozen=True)
class FrameRecord:
    index: int
    t_ns: int
    file: str                     # relative to the bundle, e.g. frames/000012.jpg


def _read_csv(path: Path, required: tuple[str, ...]) -> list[dict]:
    """Rows of a CSV log as dicts. Writers end every line with a newline, so an
    unterminated final line is the torn tail of a killed writer and is dropped."""
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError as e:
        raise BundleError(f"{path}: missing") from e
    except (OSError, UnicodeDecodeError) as e:
        raise BundleError(f"{path}: unreadable: {e}") from e
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    try:
        reader = csv.DictReader(io.StringIO(text))
        header = reader.fieldnames or []
        missing = [c for c in required if c not in header]
        if missing:
            raise BundleError(f"{path}: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
        if list(header[: len(required)]) != list(required):
            raise BundleError(f"{path}: columns must start with {','.join(required)}")
        return list(reader)
    except csv.Error as e:
        raise BundleError(f"{path}: unreadable: {e}") from e


class BundleReader:
    """Read-only view of one bundle folder."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise BundleError(f"{self.path}: not a bundle folder")
        for name in REQUIRED:
            if not (self.path / name).is_file():
                raise BundleError(f"{self.path / name}: missing (a bundle needs frames/, {', '.join(REQUIRED)})")
        for name in (*REQUIRED, "frames"):
            if (self.path / name).is_symlink():
                raise BundleError(f"{self.path / name}: a symbolic link; a bundle holds regular files only")
        if not (self.path / "frames").is_dir():
            raise BundleError(f"{self.path / 'frames'}: missing frames folder")

    @property
    def camera_yaml(self) -> Path:
        """The camera model file (vision.camera_model.CameraModel.load reads it)."""
        return self.path / "camera.yaml"

    def frames(self) -> list[FrameRecord]:
        """Frame records in file order; a torn last line is skipped, a bad line is an error."""
        p = self.path / "frames.csv"
        out: list[FrameRecord] = []
        back: list[tuple[int, int, int]] = []
        for lineno, row in enumerate(_read_csv(p, ("index", "t_ns", "file")), start=2):
            try:
                if not row.get("file"):
                    raise ValueError("empty file column")
                rec = FrameRecord(int(row["index"]), int(row["t_ns"]), row["file"])
            except (TypeError, ValueError) as e:
                raise BundleError(f"{p}:{lineno}: bad row {str(row)[:200]}") from e
            try:
                check_inside(rec.file, "file column")
            except BundleError as e:
                raise BundleError(f"{p}:{lineno}: {e}") from e
            if out and rec.t_ns <= out[-1].t_ns:
                back.append((lineno, rec.t_ns, out[-1].t_ns))
            out.append(rec)
        # one frame out of order is a glitch the stitcher skips and flags; a clock running
        # backwards (or stuck) would place almost nothing and still report success
        if len(back) > max(1, len(out) // 10):
            lineno, t, prev = back[0]
            raise BundleError(f"{p}:{lineno}: t_ns {t} does not increase (previous {prev}); "
                              f"{len(back)} of {len(out)} rows go backwards or repeat")
        return out

    def frame_path(self, rec: FrameRecord) -> Path:
        return self.path / rec.file

    def read_image(self, rec: FrameRecord) -> np.ndarray:
        """BGR image of a frame; BundleError naming the file when missing or undecodable."""
        import cv2
        p = self.frame_path(rec)
        try:
            data = np.frombuffer(read_in(self.path, check_inside(rec.file, "frame file")), dtype=np.uint8)
        except OSError as e:
            raise BundleError(f"{p}: missing frame file") from e
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if img is None:
            raise BundleError(f"{p}: unreadable image")
        return img

    def speed(self) -> np.ndarray:
        """Structured array of (t_ns, speed_mps, distance_m), in file order."""
        p = self.path / "speed.csv"
        rows = []
        for lineno, row in enumerate(_read_csv(p, ("t_ns", "speed_mps", "distance_m")), start=2):
            try:
                r = (int(row["t_ns"]), float(row["speed_mps"]), float(row["distance_m"]))
                if not np.isfinite(r[1:]).all():
                    raise ValueError("not a finite number")
                rows.append(r)
            except (TypeError, ValueError) as e:
                raise BundleError(f"{p}:{lineno}: bad row {str(row)[:200]} ({e})") from e
        return np.array(rows, dtype=[("t_ns", "i8"), ("speed_mps", "f8"), ("distance_m", "f8")])

    def pose(self) -> np.ndarray | None:
        p = self.path / "pose.csv"
        if not p.exists():
            return None
        cols = ("t_ns", "x_m", "y_m", "heading_rad", "cam_tilt_deg")
        rows = []
        for lineno, row in enumerate(_read_csv(p, cols), start=2):
            try:
                r = tuple(int(row[c]) if c == "t_ns" else float(row[c]) for c in cols)
                if not np.isfinite(r[1:]).all():
                    raise ValueError("not a finite number")
                rows.append(r)
            except (TypeError, ValueError) as e:
                raise BundleError(f"{p}:{lineno}: bad row {row!r}") from e
        return np.array(rows, dtype=[("t_ns", "i8")] + [(c, "f8") for c in cols[1:]])

    def events(self) -> list[dict]:
        p = self.path / "events.jsonl"
        if not p.exists():
            return []
        out = []
        text = p.read_text(errors="replace")
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]     # torn tail of a killed writer
        for i, line in enumerate(text.splitlines()):
            if not line.strip():
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise BundleError(f"{p}:{i + 1}: bad JSON line") from e
        return out

    def manifest(self) -> dict | None:
        p = self.path / MANIFEST
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise BundleError(f"{p}: unreadable manifest: {e}") from e


# ---- manifest ----------------------------------------------------------------
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with os.fdopen(os.open(path, os.O_RDONLY | os.O_NOFOLLOW), "rb") as fh:   # never hash through a link
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _content_entries(root: Path, rel: str = "") -> Iterator[tuple[str, os.DirEntry]]:
    """(bundle-relative path, directory entry) of every content file, in os.walk order.
    One scandir per folder and no Path per file: a long run's close lists 36 000 frames."""
    folder = os.path.join(root, rel) if rel else os.fspath(root)
    try:
        with os.scandir(folder) as it:
            entries = list(it)
    except OSError:
        return                  # as os.walk: an unreadable folder lists nothing
    dirs = sorted((e for e in entries if e.is_dir(follow_symlinks=False) or
                   (e.is_symlink() and os.path.isdir(e.path))), key=lambda e: e.name)
    files = [e for e in entries if e not in dirs and not e.is_dir(follow_symlinks=False)
             and not (e.is_symlink() and os.path.isdir(e.path))]
    dirs = [e for e in dirs if not e.name.startswith(".")]
    for e in dirs + files:
        if e.is_symlink():
            raise BundleError(f"{e.path}: a symbolic link; a bundle holds regular files only")
    dirs = [e for e in dirs if rel or e.name not in DERIVED]
    for e in sorted(files, key=lambda e: e.name):
        name = e.name
        if name.startswith(".") or name.endswith(".tmp") or ".tmp." in name:
            continue
        r = f"{rel}/{name}" if rel else name
        if r in UNHASHED:
            continue
        yield r, e
    for d in dirs:
        yield from _content_entries(root, f"{rel}/{d.name}" if rel else d.name)


def content_files(root: Path) -> Iterator[Path]:
    """Every regular file of the bundle that the manifest covers (no temporaries)."""
    for _, entry in _content_entries(root):
        yield Path(entry.path)


def file_table(root: Path, known: dict[str, dict] | None = None, trust_known: bool = False) -> dict[str, dict]:
    """sha256 and size of every content file. ``known`` holds entries hashed as they were
    written (BundleWriter's frames), so closing a long run reads no frame back: used when the
    size on disk still matches, or, with ``trust_known`` (the writer's own renamed-into-place
    files), without even a stat. Any other file is read and hashed here."""
    known = known or {}
    table = {}
    for rel, entry in _content_entries(root):
        k = known.get(rel)
        if k is not None and trust_known:
            table[rel] = {"sha256": k["sha256"], "bytes": k["bytes"]}
            continue
        size = entry.stat(follow_symlinks=False).st_size
        sha = k["sha256"] if k is not None and k.get("bytes") == size else sha256_file(Path(entry.path))
        table[rel] = {"sha256": sha, "bytes": size}
    return table


def write_manifest(root: Path, meta: dict, known: dict[str, dict] | None = None, trust_known: bool = False) -> dict:
    """Hash every file (see :func:`file_table`) and write manifest.json atomically; returns the manifest."""
    root = Path(root)
    man = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **meta,
           "files": file_table(root, known, trust_known)}
    # compact: the pure-Python indenting encoder was a third of a long run's close
    write_atomic(root / MANIFEST, json.dumps(man, separators=(",", ":")))
    return man
