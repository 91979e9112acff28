"""Turning a vehicle's finished uploads into a visible bundle: verify, then one atomic rename.

A bundle appears as ``DIR/bundles/<name>/`` only when its manifest has arrived and every
file the manifest lists has arrived complete with the manifest's sha256. The files are
hard-linked into a staging folder under ``DIR/partial/`` and the folder is renamed into
place, so a reader never sees half a bundle and a crash at any step loses nothing.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from rover.bundle import FORMAT_NAME, MANIFEST, UNHASHED
from rover.upload.partial import PartialStore, Refused, UploadInfo, _hash_file
from rover.upload.tus import check_relative_path


@dataclass
class CommitResult:
    bundle: str
    vehicle: str
    manifest_sha256: str
    files: dict[str, dict] = field(default_factory=dict)    # rel -> {"sha256", "bytes"} as the server hashed them
    already_delivered: bool = False

    def to_json(self) -> dict:
        return {"bundle": self.bundle, "vehicle": self.vehicle, "manifest_sha256": self.manifest_sha256,
                "files": self.files, "already_delivered": self.already_delivered, "verified": True}


class Incomplete(Refused):
    """The bundle cannot be committed yet: files missing or not matching the manifest."""

    def __init__(self, missing: list[str], mismatched: list[str]):
        super().__init__(409, f"bundle incomplete: {len(missing)} file(s) missing, {len(mismatched)} not matching the manifest")
        self.missing = missing
        self.mismatched = mismatched


def parse_manifest(raw: bytes, max_bundle_bytes: int) -> dict[str, dict]:
    """The manifest's file table, every path checked; Refused(422) when malformed."""
    try:
        man = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as e:
        raise Refused(422, f"manifest.json is not valid JSON: {e}") from e
    if not isinstance(man, dict) or man.get("format") != FORMAT_NAME or not isinstance(man.get("files"), dict):
        raise Refused(422, f"manifest.json is not a {FORMAT_NAME} manifest with a files table")
    files: dict[str, dict] = {}
    total = 0
    for rel, entry in man["files"].items():
        try:
            check_relative_path(rel)
        except ValueError as e:
            raise Refused(422, f"manifest.json lists a bad path: {e}") from e
        if rel in UNHASHED:
            raise Refused(422, f"manifest.json must not list {rel}")
        if (not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str) or len(entry["sha256"]) != 64
                or not isinstance(entry.get("bytes"), int) or entry["bytes"] < 0):
            raise Refused(422, f"manifest.json entry for {rel} needs a sha256 hex and a byte count")
        total += entry["bytes"]
        files[rel] = {"sha256": entry["sha256"].lower(), "bytes": entry["bytes"]}
    if total > max_bundle_bytes:
        raise Refused(413, f"bundle of {total} bytes exceeds the limit of {max_bundle_bytes}")
    return files


def _pick(uploads: list[UploadInfo], rel: str, sha: str) -> tuple[UploadInfo | None, bool]:
    """The complete upload of ``rel`` with hash ``sha``; second value: a complete one with another hash exists."""
    other = False
    for u in uploads:
        if u.path == rel and u.complete:
            if u.sha256 == sha:
                return u, False
            other = True
    return None, other


def rehash_delivered(target: Path) -> dict[str, dict]:
    man = json.loads((target / MANIFEST).read_text())
    return {rel: {"sha256": _hash_file(target / rel), "bytes": (target / rel).stat().st_size}
            for rel in man["files"]}


def commit_bundle(store: PartialStore, vehicle: str, bundle: str, manifest_sha256: str,
                  delivered_by: str | None) -> CommitResult:
    """Verify and publish ``bundle``; idempotent when the same bundle is already published.

    ``delivered_by`` is the vehicle that published an existing ``bundles/<bundle>``, if any.
    """
    target = store.bundles_dir / bundle
    if target.exists():
        try:
            same = _hash_file(target / MANIFEST) == manifest_sha256
        except OSError:
            same = False
        if not same or (delivered_by is not None and delivered_by != vehicle):
            raise Refused(409, f"a different bundle named {bundle} was already delivered")
        for u in store.of_bundle(vehicle, bundle):      # a re-send after lost client state
            store.delete(u)
        return CommitResult(bundle, vehicle, manifest_sha256, rehash_delivered(target), already_delivered=True)

    uploads = store.of_bundle(vehicle, bundle)
    man_up, _ = _pick(uploads, MANIFEST, manifest_sha256)
    if man_up is None:
        raise Incomplete([MANIFEST], [])
    files = parse_manifest(store.data_path(man_up).read_bytes(), store.max_bundle_bytes)
    chosen: dict[str, UploadInfo] = {MANIFEST: man_up}
    missing, mismatched = [], []
    for rel, entry in files.items():
        up, other = _pick(uploads, rel, entry["sha256"])
        if up is None:
            (mismatched if other else missing).append(rel)
        else:
            chosen[rel] = up
    if missing or mismatched:
        raise Incomplete(missing, mismatched)

    staging = store.root / f".commit-{uuid.uuid4().hex}"
    try:
        for rel, up in chosen.items():
            dst = staging / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(store.data_path(up), dst)
            except OSError:
                shutil.copyfile(store.data_path(up), dst)   # filesystems without hard links
        os.rename(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for u in uploads:
        store.delete(u)
    store.note_bundle_bytes(sum(u.length for u in chosen.values()))
    confirmed = {rel: {"sha256": up.sha256, "bytes": up.length} for rel, up in chosen.items() if rel != MANIFEST}
    return CommitResult(bundle, vehicle, manifest_sha256, confirmed)


def manifest_digest(raw: bytes) -> str:
    return hashlib.sha256(raw).hexdigest()
