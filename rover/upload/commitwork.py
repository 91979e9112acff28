"""The file work of a bundle commit, as plain functions of plain data: run in a thread for a small
bundle, in a worker process for a large one.

A 36 000-file commit is tens of thousands of opens, hashes, links and folder removals. Run in
threads of the server, their Python loops hold the GIL the event loop needs between two system
calls, and another vehicle's ``/status`` waited up to 0.7 s. In a process they share nothing with
the loop. Every path is opened relative to a folder descriptor (``dir_fd``): resolving a full
path per call cost more than the link itself (36 000 links: 4.1 s by path, 0.7 s by descriptor,
on this machine under load). Results are plain tuples and strings (no exceptions of ours
cross the process boundary; an ``OSError`` does, and pickles).
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import threading
from array import array
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

from core.bundle import MANIFEST
from rover.upload.tus import SAFE_PATH

DATA = "data"


class Upload(NamedTuple):
    """What the commit needs of an UploadInfo (picklable, small)."""
    id: str
    path: str
    length: int
    complete: bool
    expected_sha256: str
    updated_s: float


def warm_up() -> int:
    """Run first in a fresh worker process: the imports a commit needs, before the commit."""
    import rover.upload.assemble  # noqa: F401 (the import is the point)
    return os.getpid()


def pick(uploads: list[Upload], sha: str) -> Upload | None:
    """A complete upload among ``uploads`` (all of one path), preferring one announced with hash ``sha``."""
    done = [u for u in uploads if u.complete]
    done.sort(key=lambda u: (u.expected_sha256 != sha, -u.updated_s))
    return done[0] if done else None


def _syncfs(fd: int) -> bool:
    """Flush the whole filesystem holding ``fd`` at once (Linux); False where unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return False
    fn = getattr(libc, "syncfs", None)
    return fn is not None and fn(fd) == 0


def _sha256_fd(fd: int, fsync: bool) -> str:
    """sha256 of an open file read from where it stands (made durable first if asked)."""
    if fsync:
        os.fsync(fd)
    h = hashlib.sha256()
    while b := os.read(fd, 1 << 20):
        h.update(b)
    return h.hexdigest()


def _hash_at(root_fd: int, upload_id: str, fsync: bool) -> str:
    fd = os.open(f"{upload_id}/{DATA}", os.O_RDONLY | os.O_NOFOLLOW, dir_fd=root_fd)
    try:
        return _sha256_fd(fd, fsync)
    finally:
        os.close(fd)


def hash_uploads(root: str, ids: list[str], workers: int = 4, synced: bool = False) -> list[str]:
    """sha256 of each upload's data as it lies on the disk, after making it durable: one ``syncfs``
    for many files (36 000 journal commits otherwise), a fsync each for a few; ``synced``: the
    caller has just run syncfs on their filesystem."""
    root_fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        per_file = not (synced or (len(ids) > 32 and _syncfs(root_fd)))
        step = max(1, min(512, len(ids) // (4 * workers) or 1))
        batches = [ids[i:i + step] for i in range(0, len(ids), step)]
        with ThreadPoolExecutor(max_workers=workers) as pool:   # reads and hashing release the GIL
            return [h for batch in pool.map(lambda b: [_hash_at(root_fd, i, per_file) for i in b], batches)
                    for h in batch]
    finally:
        os.close(root_fd)


def _start_syncfs(root: str) -> tuple[threading.Thread, list[bool]]:
    """syncfs in a thread (ctypes lets go of the GIL): the uploads are complete, so it makes them
    durable while the manifest is parsed and matched."""
    out: list[bool] = []

    def run() -> None:
        fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
        try:
            out.append(_syncfs(fd))
        finally:
            os.close(fd)
    t = threading.Thread(target=run, name="syncfs")
    t.start()
    return t, out


def columns(uploads: list) -> tuple:
    """UploadInfo-likes packed for the process: ids, paths and hashes as newline-joined text,
    lengths, completeness and times as arrays. Pickling 36 000 named tuples took 0.17 s in one
    call, and even plain lists of them tens of ms, holding the GIL of the server's event loop;
    a few long strings and byte arrays cross as copies."""
    return ("\n".join([u.id for u in uploads]), "\n".join([u.path for u in uploads]),
            array("q", [u.length for u in uploads]).tobytes(),
            bytes(u.offset == u.length for u in uploads), "\n".join([u.expected_sha256 for u in uploads]),
            array("d", [u.updated_s for u in uploads]).tobytes(), len(uploads))


def _unpack(cols: tuple) -> list[Upload]:
    ids, paths, lengths, complete, shas, updated, n = cols
    if n == 0:
        return []
    return [Upload(*row) for row in zip(ids.split("\n"), paths.split("\n"), array("q", lengths),
                                         (bool(c) for c in complete), shas.split("\n"), array("d", updated))]


def verify(root: str, cols: tuple, manifest_sha256: str, max_bundle_bytes: int,
           vehicle: str) -> tuple:
    """Match the manifest to the uploads and hash the chosen ones.

    ``("ok", manifest_id, rels, ids, mismatched, files_json, n_bytes, seconds)`` (``rels`` and
    ``ids`` newline-joined, as :func:`publish` takes them; ``files_json``: the confirmation's file
    table; ``seconds``: the phases), or ``("incomplete", missing, [])`` or ``("refused", status, message)``.
    """
    from rover.upload.assemble import parse_manifest         # its Refused stays on this side
    from rover.upload.partial import Refused
    t0 = time.perf_counter()
    uploads = _unpack(cols)
    sync, synced = _start_syncfs(root) if len(uploads) > 32 else (None, [])
    try:
        by_path: dict[str, list[Upload]] = {}
        for u in uploads:
            by_path.setdefault(u.path, []).append(u)
        man = pick(by_path.get(MANIFEST, []), manifest_sha256)
        if man is None or hash_uploads(root, [man.id], workers=1)[0] != manifest_sha256:
            return ("incomplete", [MANIFEST], [])
        try:
            with open(os.path.join(root, man.id, DATA), "rb") as fh:
                files = parse_manifest(fh.read(), max_bundle_bytes, vehicle)
        except Refused as e:
            return ("refused", e.status, str(e))
        rels, chosen, missing = [], [], []
        for rel, entry in files.items():
            up = pick(by_path.get(rel, []), entry["sha256"])
            if up is None:
                missing.append(rel)
            else:
                rels.append(rel)
                chosen.append(up)
        if missing:
            return ("incomplete", missing, [])
    finally:
        if sync is not None:
            sync.join()
    t1 = time.perf_counter()
    ids = [u.id for u in chosen]
    hashes = hash_uploads(root, ids, synced=bool(synced and synced[0]))
    t2 = time.perf_counter()
    mismatched = [rel for rel, h in zip(rels, hashes) if h != files[rel]["sha256"]]
    lengths = [u.length for u in chosen]
    text = files_json(rels, hashes, lengths)
    seconds = {"parse_match_and_syncfs": t1 - t0, "hash": t2 - t1, "answer": time.perf_counter() - t2}
    return ("ok", man.id, "\n".join(rels), "\n".join(ids), mismatched, text, sum(lengths), seconds)


def files_json(rels: list[str], hashes: list[str], lengths: list[int]) -> str:
    """The confirmation's file table, encoded where it was computed (megabytes for a long run).
    Paths passed tus.check_relative_path (letters, digits, ``_.+-/``) and hashes are hex: nothing
    to escape, so the text is joined directly (10x json.dumps of the dict)."""
    if not all(map(SAFE_PATH.fullmatch, rels)):
        return json.dumps({rel: {"sha256": h, "bytes": n} for rel, h, n in zip(rels, hashes, lengths)})
    return "{" + ", ".join(f'"{rel}": {{"sha256": "{h}", "bytes": {n}}}'
                           for rel, h, n in zip(rels, hashes, lengths)) + "}"


def _fsync_fd(fd: int) -> None:
    os.fsync(fd)


def publish(root: str, bundles_dir: str, bundle: str, rels: list[str] | str, ids: list[str] | str) -> None:
    """Hard-link each upload's data as ``rel`` in a staging folder, make it durable, rename it to
    ``bundles_dir/bundle``: a reader sees the whole bundle or none of it. ``rels`` and ``ids`` may
    come as one newline-joined text each (one string crosses to a process in a copy; a list of
    36 000 is pickled item by item under the caller's GIL)."""
    if isinstance(rels, str):
        rels, ids = rels.split("\n"), str(ids).split("\n")
    staging = f".commit-{uuid.uuid4().hex}"
    root_fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    dir_fds: dict[str, int] = {}
    try:
        os.mkdir(staging, dir_fd=root_fd)
        dir_fds[""] = os.open(staging, os.O_RDONLY | os.O_DIRECTORY, dir_fd=root_fd)

        def folder(rel_dir: str) -> int:
            fd = dir_fds.get(rel_dir)
            if fd is None:
                parent, _, name = rel_dir.rpartition("/")
                pfd = folder(parent)
                os.mkdir(name, dir_fd=pfd)
                fd = dir_fds[rel_dir] = os.open(name, os.O_RDONLY | os.O_DIRECTORY, dir_fd=pfd)
            return fd

        for rel, upload_id in zip(rels, ids):
            rel_dir, _, name = rel.rpartition("/")
            dfd = folder(rel_dir)
            try:
                os.link(f"{upload_id}/{DATA}", name, src_dir_fd=root_fd, dst_dir_fd=dfd, follow_symlinks=False)
            except OSError:                      # filesystems without hard links
                shutil.copyfile(os.path.join(root, upload_id, DATA), os.path.join(root, staging, rel))
        for fd in dir_fds.values():              # the entries are durable (file data: see hash_uploads)
            _fsync_fd(fd)
        os.rename(os.path.join(root, staging), os.path.join(bundles_dir, bundle))
        bfd = os.open(bundles_dir, os.O_RDONLY | os.O_DIRECTORY)
        try:
            _fsync_fd(bfd)                       # the confirmation lets the vehicle delete its copy
        finally:
            os.close(bfd)
    except BaseException:
        shutil.rmtree(os.path.join(root, staging), ignore_errors=True)
        raise
    finally:
        for fd in dir_fds.values():
            os.close(fd)
        os.close(root_fd)


def rehash_delivered(target: str) -> tuple[str, int, int]:
    """The file table of an already published bundle, hashed afresh: (JSON, files, bytes)."""
    with open(os.path.join(target, MANIFEST), "rb") as fh:
        rels = list(json.loads(fh.read())["files"])
    tfd = os.open(target, os.O_RDONLY | os.O_DIRECTORY)
    try:
        per_file = not (len(rels) > 32 and _syncfs(tfd))
        hashes, lengths = [], []
        for rel in rels:
            fd = os.open(rel, os.O_RDONLY | os.O_NOFOLLOW, dir_fd=tfd)
            try:
                hashes.append(_sha256_fd(fd, per_file))
                lengths.append(os.fstat(fd).st_size)
            finally:
                os.close(fd)
    finally:
        os.close(tfd)
    return files_json(rels, hashes, lengths), len(rels), sum(lengths)


def remove_uploads(root: str, ids: list[str], note: str | None = None) -> None:
    """Remove the upload folders ``ids`` under ``root``, then the ``note`` that listed them.

    An upload folder holds its data and info.json only. A folder half removed when the process
    dies has no readable info.json or no data, which start-up removes; the note covers the rest.
    """
    root_fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        for name in ids:
            for leaf in ("info.json", DATA):
                try:
                    os.unlink(f"{name}/{leaf}", dir_fd=root_fd)
                except OSError:
                    pass
            try:
                os.rmdir(name, dir_fd=root_fd)
            except FileNotFoundError:
                pass
            except OSError:
                shutil.rmtree(os.path.join(root, name), ignore_errors=True)
        if note is not None:
            try:
                os.unlink(note, dir_fd=root_fd)
            except FileNotFoundError:
                pass
    finally:
        os.close(root_fd)
