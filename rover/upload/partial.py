"""Partial uploads on the ingest server's disk: ``DIR/partial/<upload id>/``.

Each upload is a folder with ``data`` (the bytes acknowledged so far, possibly followed by
the torn tail of a chunk that a crash interrupted) and ``info.json`` (owner, target bundle
and path, declared length, expected sha256 and the acknowledged offset). ``info.json`` is
replaced atomically after a chunk is written and verified, so a restarted server resumes
exactly at the last acknowledged chunk and truncates any torn tail. Chunks are not fsynced
one by one: the commit fsyncs and hashes every file before it confirms anything, and after a
power loss an upload whose data fell short of its offset is dropped (the vehicle, which keeps
its files until confirmed, sends it again). Uploads untouched for the expiry time are removed.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import hashlib
import json
import os
import shutil
import time
import uuid
import multiprocessing
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, AsyncIterator, Awaitable, Callable, Iterator

from core.errors import DiskFullError, ProtocolError
from core.fileio import write_atomic
from rover.upload.commitwork import remove_uploads, warm_up


# a file in the upload root naming, one per line, uploads to remove (of committed bundles)
FORGET_PREFIX = ".forget-"
# uploads per removal job: a stop waits for the jobs already running or queued in a process
# (up to 5), so they are kept short
REMOVE_BATCH = 250


class Refused(ProtocolError):
    """A request the server refuses, with the HTTP status that says why."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass
class UploadInfo:
    id: str
    vehicle: str
    bundle: str
    path: str
    length: int
    offset: int
    created_s: float
    updated_s: float
    expected_sha256: str = ""          # what the vehicle's manifest promises, if it said

    @property
    def complete(self) -> bool:
        return self.offset == self.length


def write_json_atomic(path: Path, obj: object, durable: bool = False) -> None:
    write_atomic(path, json.dumps(obj), durable=durable)


def _hash_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while b := fh.read(1 << 20):
            h.update(b)
    return h.hexdigest()


def _remove_trees(paths: list[Path]) -> None:
    for p in paths:
        shutil.rmtree(p, ignore_errors=True)


def tree_bytes(root: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            try:
                total += os.lstat(os.path.join(dirpath, f)).st_size
            except OSError:
                pass
    return total


class PartialStore:
    """The set of partial uploads, with the size and disk limits that guard it."""

    def __init__(self, data_dir: Path, *, expire_s: float, max_upload_bytes: int,
                 max_bundle_bytes: int, max_disk_bytes: int = 0, min_free_bytes: int = 0,
                 max_vehicle_bytes: int = 0, process_min_files: int = 2000):
        self.data_dir = Path(data_dir)
        self.root = self.data_dir / "partial"
        self.bundles_dir = self.data_dir / "bundles"
        self.expire_s = expire_s
        self.max_upload_bytes = max_upload_bytes
        self.max_bundle_bytes = max_bundle_bytes
        self.max_disk_bytes = max_disk_bytes
        self.min_free_bytes = min_free_bytes
        self.max_vehicle_bytes = max_vehicle_bytes
        self.uploads: dict[str, UploadInfo] = {}
        # uploads with a PATCH body being written, per bundle: a commit checks its bundle in O(1),
        # and no lock object is kept per upload (36 000 of them cost the commit a scan and the GC)
        self._writing: dict[tuple[str, str], dict[str, str]] = {}
        # indexes and running sums, so that creation and commit cost O(1) per file, not O(uploads)
        self._by_bundle: dict[tuple[str, str], dict[str, UploadInfo]] = {}
        self._by_path: dict[tuple[str, str, str], dict[str, UploadInfo]] = {}
        self._bundle_declared: collections.Counter[tuple[str, str]] = collections.Counter()
        self._vehicle_declared: collections.Counter[str] = collections.Counter()
        self._declared = 0               # sum of lengths of all partial uploads
        self._acked = 0                  # sum of their acknowledged offsets
        # per vehicle, this process: acknowledged chunk bytes, bytes of refused or torn chunks, 460s
        self.counters: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
        self._bundles_bytes = 0
        # removals of committed uploads get a thread of their own: in the default executor, 36 000
        # of them would hold up every asyncio.to_thread (a commit's answer waited 20 s behind them)
        self._remover = ThreadPoolExecutor(max_workers=1, thread_name_prefix="partial-remove")
        # the file work of a commit of this many files or more (hashes, links, removals) runs in
        # worker processes, started at the first such commit: in threads it held the event loop's GIL
        self.process_min_files = process_min_files
        self._procs: ProcessPoolExecutor | None = None
        self.root.mkdir(parents=True, exist_ok=True)
        self.bundles_dir.mkdir(parents=True, exist_ok=True)
        self._load()

    def close(self) -> None:
        """Stop promptly: removals not yet begun are cancelled (their notes stay for start-up), the
        one running finishes."""
        self._remover.shutdown(wait=True, cancel_futures=True)
        if self._procs is not None:
            self._procs.shutdown(wait=True, cancel_futures=True)
            self._procs = None

    def _pool(self, n_files: int) -> Executor | None:
        if n_files < self.process_min_files:
            return None                   # asyncio's default thread pool
        if self._procs is None:
            # spawn, not fork: a fork of a threaded server could copy a held lock
            self._procs = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn"))
        return self._procs

    def commit_runner(self, n_files: int) -> Callable[..., Awaitable[Any]]:
        """``await run(fn, *args)``: ``fn`` (of rover.upload.commitwork) off the event loop, in a
        process for a bundle of ``n_files`` or more, else in a thread."""
        pool = self._pool(n_files)

        async def run(fn: Callable[..., Any], *args: Any) -> Any:
            return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)
        return run

    def __enter__(self) -> "PartialStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- start-up ------------------------------------------------------------
    def _load(self) -> None:
        # uploads of committed bundles whose removal a stop or a crash cut short
        names = {e.name for e in self.root.iterdir()}
        for note in sorted(n for n in names if n.startswith(FORGET_PREFIX)):
            try:
                ids = (self.root / note).read_text(errors="replace").split("\n")
            except OSError:
                continue          # left to the dot-name clean-up below
            # only this folder's own entries: a note never reaches outside the upload root
            gone = {i for i in ids if i in names and not i.startswith(".")}
            remove_uploads(str(self.root), sorted(gone), note)
            names -= gone | {note}
        for entry in (self.root / name for name in sorted(names)):   # the folder listed once
            if entry.name.startswith("."):
                # a creation or commit staging folder that a crash left behind
                shutil.rmtree(entry, ignore_errors=True)
                continue
            try:
                raw = json.loads((entry / "info.json").read_text())
                info = UploadInfo(**raw)
                size = (entry / "data").stat().st_size
            except (OSError, ValueError, TypeError):
                shutil.rmtree(entry, ignore_errors=True)
                continue
            if size < info.offset:
                shutil.rmtree(entry, ignore_errors=True)   # acknowledged bytes lost: not trustworthy
                continue
            if size > info.offset:
                os.truncate(entry / "data", info.offset)  # torn tail of an interrupted chunk
            self._add(info)
        self._bundles_bytes = tree_bytes(self.bundles_dir)
        self.expire()

    # ---- index ---------------------------------------------------------------
    def _add(self, info: UploadInfo) -> None:
        self.uploads[info.id] = info
        self._by_bundle.setdefault((info.vehicle, info.bundle), {})[info.id] = info
        self._by_path.setdefault((info.vehicle, info.bundle, info.path), {})[info.id] = info
        self._bundle_declared[(info.vehicle, info.bundle)] += info.length
        self._vehicle_declared[info.vehicle] += info.length
        self._declared += info.length
        self._acked += info.offset

    def _forget(self, info: UploadInfo) -> None:
        if self.uploads.pop(info.id, None) is None:
            return
        for index, key in ((self._by_bundle, (info.vehicle, info.bundle)),
                           (self._by_path, (info.vehicle, info.bundle, info.path))):
            group = index.get(key)
            if group is not None:
                group.pop(info.id, None)
                if not group:
                    del index[key]
        self._bundle_declared[(info.vehicle, info.bundle)] -= info.length
        if self._bundle_declared[(info.vehicle, info.bundle)] <= 0:
            del self._bundle_declared[(info.vehicle, info.bundle)]
        self._vehicle_declared[info.vehicle] -= info.length
        self._declared -= info.length
        self._acked -= info.offset

    def of_vehicle(self, vehicle: str) -> list[UploadInfo]:
        return [u for (v, _), group in self._by_bundle.items() if v == vehicle for u in group.values()]

    def of_path(self, vehicle: str, bundle: str, path: str) -> list[UploadInfo]:
        return list(self._by_path.get((vehicle, bundle, path), {}).values())

    def declared_bytes(self, vehicle: str) -> int:
        return self._vehicle_declared.get(vehicle, 0)

    # ---- lookup --------------------------------------------------------------
    def get(self, vehicle: str, upload_id: str) -> UploadInfo:
        info = self.uploads.get(upload_id)
        if info is None or info.vehicle != vehicle:   # another vehicle's upload does not exist for you
            raise Refused(404, "no such upload")
        if self.is_expired(info):
            self.delete(info)
            raise Refused(410, "upload expired")
        return info

    def of_bundle(self, vehicle: str, bundle: str) -> list[UploadInfo]:
        return list(self._by_bundle.get((vehicle, bundle), {}).values())

    def data_path(self, info: UploadInfo) -> Path:
        return self.root / info.id / "data"

    def expires_at(self, info: UploadInfo) -> float:
        return info.updated_s + self.expire_s

    def is_expired(self, info: UploadInfo) -> bool:
        return time.time() > self.expires_at(info)

    # ---- space ---------------------------------------------------------------
    def note_bundle_bytes(self, delta: int) -> None:
        self._bundles_bytes += delta

    def _check_space(self, vehicle: str, length: int) -> None:
        if self.max_vehicle_bytes and self.declared_bytes(vehicle) + length > self.max_vehicle_bytes:
            # declared, not written, bytes: one vehicle must not reserve the disk of all the others
            raise DiskFullError(f"vehicle {vehicle}'s quota reached: {length} more bytes do not fit in "
                                f"{self.max_vehicle_bytes} (its partial uploads declare {self.declared_bytes(vehicle)})")
        reserved = self._declared
        if self.max_disk_bytes and self._bundles_bytes + reserved + length > self.max_disk_bytes:
            raise DiskFullError(f"server storage quota reached: {length} more bytes do not fit in "
                                f"{self.max_disk_bytes} (bundles {self._bundles_bytes}, partial {reserved})")
        if self.min_free_bytes:
            st = os.statvfs(self.root)
            pending = self._declared - self._acked
            free = st.f_bavail * st.f_frsize
            if free - pending - length < self.min_free_bytes:
                raise DiskFullError(f"server disk nearly full: {free} bytes free, {pending} promised, "
                                    f"{length} asked, {self.min_free_bytes} kept free")

    # ---- creation / termination ---------------------------------------------
    def find(self, vehicle: str, bundle: str, path: str, length: int, expected_sha256: str) -> UploadInfo | None:
        """An upload of the very same file that exists already (the vehicle lost its upload state)."""
        if not expected_sha256:
            return None
        for u in self.of_path(vehicle, bundle, path):
            if (u.length, u.expected_sha256) == (length, expected_sha256) and not self.is_expired(u):
                return u
        return None

    def create(self, vehicle: str, bundle: str, path: str, length: int, expected_sha256: str = "") -> UploadInfo:
        if length > self.max_upload_bytes:
            raise Refused(413, f"upload of {length} bytes exceeds the limit of {self.max_upload_bytes}")
        in_bundle = self._bundle_declared.get((vehicle, bundle), 0)
        if in_bundle + length > self.max_bundle_bytes:
            raise Refused(413, f"bundle {bundle} would exceed the limit of {self.max_bundle_bytes} bytes")
        self._check_space(vehicle, length)
        now = time.time()
        info = UploadInfo(uuid.uuid4().hex, vehicle, bundle, path, length, 0, now, now, expected_sha256)
        staging = self.root / f".new-{info.id}"
        try:
            staging.mkdir()
            (staging / "data").touch()
            write_json_atomic(staging / "info.json", asdict(info))
            os.rename(staging, self.root / info.id)
        except OSError as e:
            shutil.rmtree(staging, ignore_errors=True)
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFullError(f"server disk full while creating an upload: {e.strerror}") from e
            raise
        self._add(info)
        if self._procs is None and len(self._by_bundle[(vehicle, bundle)]) >= self.process_min_files:
            # this bundle's commit will run in the worker processes: start them now, not then
            self._pool(self.process_min_files).submit(warm_up)
        return info

    def delete(self, info: UploadInfo) -> None:
        self._forget(info)
        shutil.rmtree(self.root / info.id, ignore_errors=True)

    async def delete_many_soon(self, infos: list[UploadInfo], batch: int = REMOVE_BATCH) -> None:
        """:meth:`delete_many_later`, forgetting ``batch`` at a time so other requests are served between.

        A request waiting meanwhile advances one step (accept, read, answer) per batch, so a batch
        must be short: with 2 000 a batch took 12 ms and another vehicle's /status 80 ms."""
        for i in range(0, len(infos), batch):
            self.delete_many_later(infos[i:i + batch])
            await asyncio.sleep(0)

    def delete_many_later(self, infos: list[UploadInfo]) -> None:
        """Forget ``infos`` now; remove their folders in a worker thread (a commit does not wait on it).

        The folders are renamed to dot-names first, which start-up removes should the
        process die before the thread is done.
        """
        for info in infos:
            self._forget(info)
        ids = [info.id for info in infos]
        # tens of thousands of removals must not stall the event loop: in the thread, or with
        # many, in a commit process
        pool = self._procs if self._procs is not None and len(ids) >= 64 else self._remover
        for i in range(0, len(ids), REMOVE_BATCH):
            part = ids[i:i + REMOVE_BATCH]
            # the ids first, in a note that start-up honours: a stop cancels the removals not yet
            # begun (a 36 000-file bundle's took minutes on a busy disk) and a crash loses none
            note = f"{FORGET_PREFIX}{uuid.uuid4().hex}"
            (self.root / note).write_text("\n".join(part))
            pool.submit(remove_uploads, str(self.root), part, note)

    def expire(self) -> int:
        gone = [u for u in self.uploads.values() if self.is_expired(u)]
        for u in gone:
            self.delete(u)
        return len(gone)

    def _save(self, info: UploadInfo) -> None:
        write_json_atomic(self.root / info.id / "info.json", asdict(info))

    # ---- data ----------------------------------------------------------------
    @contextlib.contextmanager
    def writing(self, info: UploadInfo) -> Iterator[None]:
        """Mark ``info`` as being written for the block; Refused(423) if it already is."""
        key = (info.vehicle, info.bundle)
        busy = self._writing.setdefault(key, {})
        if info.id in busy:
            raise Refused(423, "another PATCH of this upload is in progress")
        busy[info.id] = info.path
        try:
            yield
        finally:
            del busy[info.id]
            if not busy:
                del self._writing[key]

    def is_writing(self, info: UploadInfo) -> bool:
        return info.id in self._writing.get((info.vehicle, info.bundle), {})

    def writing_paths(self, vehicle: str, bundle: str) -> list[str]:
        """Paths of ``bundle`` with a PATCH body being written now."""
        return sorted(self._writing.get((vehicle, bundle), {}).values())

    async def append(self, info: UploadInfo, offset: int, body: AsyncIterator[bytes],
                     expected_digest: bytes | None) -> int:
        """Write one PATCH body at ``offset``; acknowledge it only if whole and verified.

        On any failure (checksum, too long, client gone, disk full) the data file is cut
        back to the acknowledged offset so the upload stays exactly resumable.
        """
        if offset != info.offset:
            raise Refused(409, f"Upload-Offset {offset} does not match the server's offset {info.offset}")
        path = self.data_path(info)
        h = hashlib.sha256()
        written = 0
        ok = False
        try:
            with path.open("r+b") as fh:
                fh.seek(offset)
                async for piece in body:
                    if offset + written + len(piece) > info.length:
                        raise Refused(413, f"body runs past the declared Upload-Length {info.length}")
                    fh.write(piece)
                    h.update(piece)
                    written += len(piece)
                if expected_digest is not None and h.digest() != expected_digest:
                    self.counters[info.vehicle]["checksum_mismatches"] += 1
                    raise Refused(460, "Upload-Checksum does not match the chunk: chunk discarded, send it again")
            if written:               # an empty PATCH does not renew the expiry
                done = replace(info, offset=offset + written, updated_s=time.time())
                self._save(done)      # only a saved offset counts as acknowledged
                if info.id in self.uploads:
                    self._acked += written
                info.offset, info.updated_s = done.offset, done.updated_s
            ok = True
        except OSError as e:
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFullError(f"server disk full: {e.strerror}") from e
            raise
        finally:
            if not ok:
                self.counters[info.vehicle]["bytes_discarded"] += written
                try:
                    os.truncate(path, info.offset)
                except OSError:
                    pass
        self.counters[info.vehicle]["bytes_received"] += written
        return info.offset
