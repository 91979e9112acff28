"""Repairing a bundle whose writer died (``rover bundle repair``), and re-hashing one.

Repair never invents data: it removes temporaries, cuts torn final lines, drops
frames.csv rows whose image is gone, and writes manifest.json from what is there
(the old manifest's metadata when readable, else rebuilt from events and frames).
"""
from __future__ import annotations

import datetime as dt
import json
import os
import re
from pathlib import Path

from core.bundle import MANIFEST, BundleReader, write_manifest
from rover.bundle_lock import BundleLock
from core.configschema import safe_load_bounded
from core.errors import BundleError, ConfigError
from core.safepath import links_under

_LOG_SUFFIXES = (".csv", ".jsonl")


def _is_temporary(p: Path) -> bool:
    return p.name.endswith(".tmp") or ".tmp." in p.name


def _cut_torn_tail(p: Path) -> bool:
    data = p.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    with p.open("r+b") as fh:
        fh.truncate(data.rfind(b"\n") + 1)
    return True


def _drop_missing_frames(root: Path) -> int:
    p = root / "frames.csv"
    lines = p.read_text().splitlines(keepends=True)
    rd = BundleReader(root)
    missing = {rec.index for rec in rd.frames() if not rd.frame_path(rec).is_file()}
    if not missing:
        return 0
    kept = [lines[0]] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) not in missing]
    tmp = p.with_name(".frames.csv.tmp")
    tmp.write_text("".join(kept))
    os.replace(tmp, p)
    return len(missing)


def _rebuilt_meta(root: Path) -> dict:
    rd = BundleReader(root)
    frames = rd.frames()
    events = rd.events()
    vehicle = None
    cfg = root / "config.yaml"
    if cfg.is_file():
        try:
            vehicle = ((safe_load_bounded(cfg.read_text(), str(cfg)) or {}).get("vehicle") or {}).get("id")
        except (ConfigError, AttributeError, UnicodeDecodeError):
            vehicle = None
    m = re.match(r"(\d{8}T\d{6}Z)_(.+?)(-\d+)?$", root.name)
    if vehicle is None and m:
        vehicle = m.group(2)
    start = events[0].get("utc") if events else None
    if start is None and m:
        start = dt.datetime.strptime(m.group(1), "%Y%m%dT%H%M%SZ").strftime("%Y-%m-%dT%H:%M:%SZ")
    run_time = (frames[-1].t_ns - frames[0].t_ns) / 1e9 if len(frames) > 1 else 0.0
    return {"vehicle": vehicle or "unknown", "start_utc": start,
            "stop_utc": events[-1].get("utc") if events else None,
            "run_time_s": round(run_time, 3), "stop_reason": "interrupted (repaired)",
            "counts": {"frames": len(frames)}}


def _old_meta(root: Path) -> dict | None:
    p = root / MANIFEST
    try:
        man = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(man, dict):
        return None
    return {k: v for k, v in man.items() if k not in ("format", "version", "files")}


def repair_bundle(path: str | Path) -> list[str]:
    """Make a bundle sound; returns what was done (empty = nothing needed but the manifest)."""
    root = Path(path)
    BundleReader(root)          # refuses a folder that is not a bundle at all
    links = links_under(root)
    if links:                   # repair would truncate, hash and deliver what they point to
        raise BundleError(f"{links[0]}: a symbolic link in the bundle ({len(links)} in all); "
                          "a bundle holds regular files only: replace or remove the link(s), then repair")
    actions = []
    for p in sorted(root.rglob("*")):
        if p.is_file() and _is_temporary(p):
            p.unlink()
            actions.append(f"removed temporary {p.relative_to(root)}")
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in _LOG_SUFFIXES and _cut_torn_tail(p):
            actions.append(f"cut the torn last line of {p.relative_to(root)}")
    n = _drop_missing_frames(root)
    if n:
        actions.append(f"dropped {n} frames.csv row(s) whose image is missing")
    meta = _old_meta(root)
    if meta is None:
        meta = _rebuilt_meta(root)
        actions.append("rebuilt manifest metadata from events and frames")
    else:
        meta.setdefault("counts", {})["frames"] = len(BundleReader(root).frames())
    meta["repaired_utc"] = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    write_manifest(root, meta)
    actions.append("wrote manifest.json")
    return actions


def repair_if_abandoned(path: str | Path) -> list[str] | None:
    """Repair a bundle without manifest.json whose writer is gone (its folder lock is free);
    None while a writer still holds it (a run being recorded) or when it has a manifest."""
    root = Path(path)
    if (root / MANIFEST).is_file():
        return None
    with BundleLock(root) as lock:
        if not lock.try_acquire():
            return None
        return repair_bundle(root)


def rehash_bundle(path: str | Path, **meta_updates) -> dict:
    """Rewrite manifest.json after files were added (e.g. sim/ ground truth), keeping its metadata."""
    root = Path(path)
    meta = _old_meta(root)
    if meta is None:
        raise BundleError(f"{root / MANIFEST}: missing or unreadable; use `rover bundle repair`")
    meta.update(meta_updates)
    return write_manifest(root, meta)
