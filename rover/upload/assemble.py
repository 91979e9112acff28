"""Turning a vehicle's finished uploads into a visible bundle: verify, then one atomic rename.

A bundle appears as ``DIR/bundles/<name>/`` only when its manifest has arrived and every
file the manifest lists has arrived complete, been fsynced and hashed from the disk to the
manifest's sha256. The files are
hard-linked into a staging folder under ``DIR/partial/`` and the folder is renamed into
place, so a reader never sees half a bundle and a crash at any step loses nothing. The file
work itself is in :mod:`rover.upload.commitwork` (off the event loop: a thread, or a process
for a large bundle); this module decides and keeps the server's books.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass

from core.bundle import FORMAT_NAME, MANIFEST, UNHASHED
from rover.upload import commitwork as work
from rover.upload.partial import PartialStore, Refused, _hash_file
from rover.upload.tus import SAFE_PATH, check_relative_path

log = logging.getLogger("rover.ingest")


@dataclass
class CommitResult:
    bundle: str
    vehicle: str
    manifest_sha256: str
    files_json: str = "{}"     # rel -> {"sha256", "bytes"} as the server hashed them, encoded JSON
    n_files: int = 0
    n_bytes: int = 0
    already_delivered: bool = False

    @property
    def files(self) -> dict[str, dict]:
        return json.loads(self.files_json)

    def to_json_text(self) -> str:
        """The answer's body; the (large) file table is spliced in as it was encoded."""
        head = json.dumps({"bundle": self.bundle, "vehicle": self.vehicle, "manifest_sha256": self.manifest_sha256,
                           "already_delivered": self.already_delivered, "verified": True})
        return head[:-1] + ', "files": ' + self.files_json + "}"


class Incomplete(Refused):
    """The bundle cannot be committed yet: files missing or not matching the manifest."""

    def __init__(self, missing: list[str], mismatched: list[str]):
        super().__init__(409, f"bundle incomplete: {len(missing)} file(s) missing, {len(mismatched)} not matching the manifest")
        self.missing = missing
        self.mismatched = mismatched


def parse_manifest(raw: bytes, max_bundle_bytes: int, vehicle: str | None = None) -> dict[str, dict]:
    """The manifest's file table, every path checked; Refused(422) when malformed.

    With ``vehicle``, the manifest must name that vehicle (403 otherwise).
    """
    try:
        man = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as e:
        raise Refused(422, f"manifest.json is not valid JSON: {e}") from e
    if not isinstance(man, dict) or man.get("format") != FORMAT_NAME or not isinstance(man.get("files"), dict):
        raise Refused(422, f"manifest.json is not a {FORMAT_NAME} manifest with a files table")
    if vehicle is not None and man.get("vehicle") != vehicle:
        raise Refused(403, f"manifest.json names vehicle {str(man.get('vehicle'))[:64]!r}, not {vehicle}")
    files: dict[str, dict] = {}
    total = 0
    safe = SAFE_PATH.fullmatch           # one match per path; the full check only to say what is wrong
    for rel, entry in man["files"].items():
        if len(rel) > 512 or not safe(rel):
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
    folders = {rel.rsplit("/", i)[0] for rel in files for i in range(1, rel.count("/") + 1)}
    clash = sorted(folders & files.keys())
    if clash:                     # 'a' and 'a/b': one path cannot be a file and a folder
        raise Refused(422, f"manifest.json lists {clash[0]} both as a file and as a folder")
    if total > max_bundle_bytes:
        raise Refused(413, f"bundle of {total} bytes exceeds the limit of {max_bundle_bytes}")
    return files


async def commit_bundle(store: PartialStore, vehicle: str, bundle: str, manifest_sha256: str,
                        delivered_by: str | None) -> CommitResult:
    """Verify and publish ``bundle``; idempotent when the same bundle is already published.

    The sha256 the answer carries are computed here, from the fsynced files, so a
    confirmation always describes what the server holds on its disk. ``delivered_by`` is
    the vehicle that published an existing ``bundles/<bundle>``, if any. The file work runs
    in :mod:`rover.upload.commitwork`: a thread for a small bundle, a process for a large one.
    """
    target = store.bundles_dir / bundle
    uploads = store.of_bundle(vehicle, bundle)
    run = store.commit_runner(len(uploads))
    if target.exists():
        try:
            same = _hash_file(target / MANIFEST) == manifest_sha256
        except OSError:
            same = False
        if not same or (delivered_by is not None and delivered_by != vehicle):
            raise Refused(409, f"a different bundle named {bundle} was already delivered")
        await store.delete_many_soon(uploads)     # a re-send after lost client state
        text, n_files, n_bytes = await run(work.rehash_delivered, str(target))
        return CommitResult(bundle, vehicle, manifest_sha256, text, n_files, n_bytes, already_delivered=True)

    t0 = time.perf_counter()
    cols = work.columns(uploads)     # a few ms of C joins for 36 000: no need to yield
    res = await run(work.verify, str(store.root), cols, manifest_sha256, store.max_bundle_bytes, vehicle)
    if res[0] == "incomplete":
        raise Incomplete(res[1], res[2])
    if res[0] == "refused":
        raise Refused(res[1], res[2])
    _, man_id, rels_text, ids_text, mismatched, text, n_bytes, seconds = res
    t1 = time.perf_counter()
    ids = ids_text.split("\n") if ids_text else []
    if mismatched:
        by_rel = dict(zip(rels_text.split("\n"), ids))
        for rel in mismatched:          # useless now; a re-send starts afresh
            info = store.uploads.get(by_rel[rel])
            if info is not None:
                store.delete(info)
        raise Incomplete([], mismatched)
    if target.exists() or man_id not in store.uploads or not all(i in store.uploads for i in ids):
        raise Refused(423, f"bundle {bundle} changed while it was verified; commit again")
    man_bytes = store.uploads[man_id].length
    sep = "\n" if ids_text else ""
    await run(work.publish, str(store.root), str(store.bundles_dir), bundle,
              rels_text + sep + MANIFEST, ids_text + sep + man_id)
    t2 = time.perf_counter()
    await store.delete_many_soon(store.of_bundle(vehicle, bundle))
    log.info("commit %s: %d files; verify %.2f s (%s), publish %.2f s, forget %.2f s",
             bundle, len(ids) + 1, t1 - t0, ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items()),
             t2 - t1, time.perf_counter() - t2)
    store.note_bundle_bytes(n_bytes + man_bytes)
    return CommitResult(bundle, vehicle, manifest_sha256, text, len(ids), n_bytes)
