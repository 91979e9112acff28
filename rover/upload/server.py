"""The ingest server: tus 1.0 endpoints, bundle commit and status on aiohttp.

Routes (all but OPTIONS need ``Authorization: Bearer <token>``; ``/files`` routes also
``Tus-Resumable: 1.0.0``):

- ``OPTIONS /files/``: tus discovery (version, extensions, max size, checksum algorithm).
- ``POST /files/``: create an upload; ``Upload-Metadata`` carries ``bundle``, ``path`` and
  optionally ``sha256``; the same file created again gets the existing upload back.
- ``HEAD|PATCH|DELETE /files/<id>``: offset, append one checksummed chunk, terminate.
- ``GET /bundles/<name>/uploads``: this vehicle's partial uploads of the bundle (for a resume).
- ``POST /bundles/<name>/commit`` with ``{"manifest_sha256": hex}``: verify and publish;
  answers the sha256 of every manifest file as the server computed it.
- ``GET /status``: what this vehicle delivered, what rover-hfr made of it, what is partial.
"""
from __future__ import annotations

import asyncio
import email.utils
import json
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import AsyncIterator

from aiohttp import web

from core.bundle import MANIFEST
from core.configschema import opt
from core.errors import DiskFullError, ProtocolError
from rover.upload import tus
from rover.upload.guard import ConnectionGuard, Listener
from rover.upload.assemble import CommitResult, Incomplete, commit_bundle
from rover.upload.hfrqueue import IngestDB
from rover.upload.partial import PartialStore, Refused, UploadInfo, _hash_file
from rover.upload.loopwatch import LoopWatch
from rover.upload.tokens import TokenStore
from rover.upload.worker import EngineOptions

log = logging.getLogger("rover.ingest")

MB = 1 << 20
REAPER = web.AppKey("reaper", asyncio.Task)
READ_STALL_S = 30.0       # a PATCH body that stops flowing this long is dropped (and cut back)


@dataclass
class IngestConfig(EngineOptions):
    """rover-ingest's YAML keys and options (the engine keys from EngineOptions come first)."""
    data: Path = opt(Path("ingest"), help="data folder: partial/, bundles/, logs/, ingest.sqlite")
    host: str = opt("127.0.0.1", help="address to listen on")
    port: int = opt(8470, min=0, max=65535, help="TCP port")
    tokens: Path = opt(Path("tokens.txt"), help="per-vehicle tokens file")
    expire_hours: float = opt(72.0, min=0.0, max=24 * 365.0, help="partial uploads untouched this long are removed")
    hfr_command: str = opt("rover-hfr", help="command run by the worker with the bundle path appended")
    max_bundle_mb: float = opt(20000.0, min=0.001, max=1e7, help="largest bundle accepted")
    max_disk_mb: float = opt(0.0, min=0.0, max=1e9, help="quota for the data folder; 0 = only the disk's size")
    min_free_mb: float = opt(100.0, min=0.0, max=1e9, help="refuse uploads that would leave less free disk")
    max_vehicle_mb: float = opt(40000.0, min=0.0, max=1e9,
                                help="bytes one vehicle's partial uploads may declare in all; 0 = no quota")
    worker: bool = opt(True, help="start the rover-hfr worker process")
    max_connections: int = opt(1000, min=8, max=1_000_000,
                               help="open connections at most; the longest-idle one is closed for a new one")
    max_connections_per_client: int = opt(256, min=1, max=1_000_000, help="open connections per client address")
    header_timeout_s: float = opt(10.0, min=0.05, max=3600.0,
                                  help="a connection must send a whole request head this soon after opening or its last answer")
    commit_process_files: int = opt(2000, min=0, max=100_000_000,
                                    help="a commit of this many files or more hashes and links them in a "
                                         "worker process, off the event loop's GIL (0: every commit)")
    loop_warn_ms: float = opt(100.0, min=0.0, max=60_000.0,
                              help="log a warning when the event loop or the garbage collector held every "
                                   "request this long (0: off)")


def _http_date(t: float) -> str:
    return email.utils.formatdate(t, usegmt=True)


class IngestServer:
    def __init__(self, cfg: IngestConfig, tokens: TokenStore):
        self.cfg = cfg
        self.tokens = tokens
        self.store = PartialStore(cfg.data, expire_s=cfg.expire_hours * 3600.0,
                                  max_upload_bytes=int(cfg.max_bundle_mb * MB),
                                  max_bundle_bytes=int(cfg.max_bundle_mb * MB),
                                  max_disk_bytes=int(cfg.max_disk_mb * MB),
                                  min_free_bytes=int(cfg.min_free_mb * MB),
                                  max_vehicle_bytes=int(cfg.max_vehicle_mb * MB),
                                  process_min_files=cfg.commit_process_files)
        self.db = IngestDB(cfg.data)
        self.guard = ConnectionGuard(max_connections=cfg.max_connections,
                                     max_per_client=cfg.max_connections_per_client,
                                     header_timeout_s=cfg.header_timeout_s)
        self._commit_locks: dict[str, asyncio.Lock] = {}
        # a commit's record is an SQLite transaction, i.e. a fsync: on a busy disk hundreds of ms
        # that must not stop the event loop; one thread with a connection of its own writes it
        self._db_writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ingest-db")
        self._writer_db: IngestDB | None = None
        self._reconcile()

    def close(self) -> None:
        self._db_writer.submit(self._close_writer_db).result()
        self._db_writer.shutdown(wait=True)
        self.store.close()
        self.db.close()

    def _close_writer_db(self) -> None:
        if self._writer_db is not None:
            self._writer_db.close()
            self._writer_db = None

    def _record_received(self, *args) -> None:
        if self._writer_db is None:          # made in, and only used by, the writer thread
            self._writer_db = IngestDB(self.cfg.data)
        self._writer_db.record_received(*args)

    def __enter__(self) -> "IngestServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reconcile(self) -> None:
        """Record bundles published just before a crash that did not reach the database."""
        for folder in sorted(self.store.bundles_dir.iterdir()):
            if folder.name.startswith(".") or self.db.delivered_by(folder.name) is not None:
                continue
            try:
                man = json.loads((folder / MANIFEST).read_text())
                self.db.record_received(folder.name, str(man.get("vehicle", "?")), len(man["files"]),
                                        sum(int(e["bytes"]) for e in man["files"].values()),
                                        _hash_file(folder / MANIFEST))
            except (OSError, ValueError, KeyError, TypeError) as e:
                log.warning("bundle folder %s has no readable manifest: %s", folder, e)

    # ---- app -----------------------------------------------------------------
    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._middleware], client_max_size=4 * MB)
        app.router.add_route("OPTIONS", "/files/", self.options)
        app.router.add_post("/files/", self.create)
        app.router.add_route("HEAD", "/files/{id}", self.head)
        app.router.add_patch("/files/{id}", self.patch)
        app.router.add_delete("/files/{id}", self.delete)
        app.router.add_post("/bundles/{name}/commit", self.commit)
        app.router.add_get("/bundles/{name}/uploads", self.bundle_uploads)
        app.router.add_get("/status", self.status)
        app.on_startup.append(self._start_reaper)
        app.on_cleanup.append(self._stop_reaper)
        app.cleanup_ctx.append(self._watch_loop)
        return app

    async def _watch_loop(self, app: web.Application) -> AsyncIterator[None]:
        async with LoopWatch(self.cfg.loop_warn_ms):
            yield

    async def _start_reaper(self, app: web.Application) -> None:
        period = max(1.0, min(60.0, self.cfg.expire_hours * 3600.0 / 4))

        async def reap() -> None:
            while True:
                await asyncio.sleep(period)
                n = self.store.expire()
                if n:
                    log.info("removed %d expired partial upload(s)", n)
        app[REAPER] = asyncio.create_task(reap())

    async def _stop_reaper(self, app: web.Application) -> None:
        app[REAPER].cancel()

    async def listen(self, runner: web.AppRunner, host: str, port: int) -> Listener:
        """Serve ``runner`` (set up) on host:port through the connection guard."""
        assert runner.server is not None
        return await self.guard.listen(runner.server, host, port)

    @web.middleware
    async def _middleware(self, request: web.Request, handler) -> web.StreamResponse:
        transport = request.transport
        self.guard.request_started(transport)      # a connection in a handler is never evicted
        try:
            return await self._answer(request, handler)
        finally:
            self.guard.request_done(transport)

    async def _answer(self, request: web.Request, handler) -> web.StreamResponse:
        try:
            if request.method != "OPTIONS":
                vehicle = self.tokens.vehicle_for_header(request.headers.get("Authorization"))
                if vehicle is None:
                    raise Refused(401, "missing or wrong bearer token")
                request["vehicle"] = vehicle
                if request.path.startswith("/files") and request.headers.get("Tus-Resumable") != tus.TUS_VERSION:
                    raise Refused(412, f"Tus-Resumable {tus.TUS_VERSION} required")
            resp = await handler(request)
        except Incomplete as e:
            resp = web.json_response({"error": str(e), "missing": e.missing, "mismatched": e.mismatched}, status=409)
        except Refused as e:
            resp = web.json_response({"error": str(e)}, status=e.status)
            if e.status == 401:
                resp.headers["WWW-Authenticate"] = 'Bearer realm="rover-ingest"'
            if e.status == 412:
                resp.headers["Tus-Version"] = tus.TUS_VERSION
        except DiskFullError as e:
            log.warning("storage full: %s", e)
            resp = web.json_response({"error": str(e)}, status=507)
        except ProtocolError as e:
            resp = web.json_response({"error": str(e)}, status=400)
        except web.HTTPException as e:
            resp = e
        except ConnectionError as e:
            # the client went away mid-body; the chunk was already cut back, nothing to answer
            log.info("%s %s: connection lost: %s", request.method, request.path, e)
            resp = web.json_response({"error": "connection lost"}, status=400)
        resp.headers["Tus-Resumable"] = tus.TUS_VERSION
        return resp

    # ---- tus -----------------------------------------------------------------
    def _upload_headers(self, info: UploadInfo) -> dict[str, str]:
        return {"Upload-Offset": str(info.offset), "Upload-Length": str(info.length),
                "Upload-Expires": _http_date(self.store.expires_at(info)), "Cache-Control": "no-store"}

    async def options(self, request: web.Request) -> web.Response:
        return web.Response(status=204, headers={
            "Tus-Version": tus.TUS_VERSION, "Tus-Extension": tus.TUS_EXTENSIONS,
            "Tus-Max-Size": str(self.store.max_upload_bytes), "Tus-Checksum-Algorithm": tus.CHECKSUM_ALGORITHM})

    async def create(self, request: web.Request) -> web.Response:
        if "Upload-Defer-Length" in request.headers:
            raise Refused(400, "Upload-Defer-Length is not supported: declare Upload-Length")
        length = tus.parse_nonneg_int(request.headers.get("Upload-Length"), "Upload-Length")
        meta = tus.decode_metadata(request.headers.get("Upload-Metadata", ""))
        if "bundle" not in meta or "path" not in meta:
            raise ProtocolError("Upload-Metadata must carry 'bundle' and 'path'")
        bundle = tus.check_bundle_name(meta["bundle"])
        path = tus.check_relative_path(meta["path"])
        expected = meta.get("sha256", "").lower()
        if expected and (len(expected) != 64 or any(c not in "0123456789abcdef" for c in expected)):
            raise ProtocolError("Upload-Metadata 'sha256' must be 64 hex digits")
        self._check_owner(bundle, request["vehicle"])
        with_body = (request.content_length or 0) > 0 or "chunked" in request.headers.get("Transfer-Encoding", "")
        if with_body and request.content_type != tus.OFFSET_CONTENT_TYPE:
            raise Refused(415, f"Content-Type must be {tus.OFFSET_CONTENT_TYPE} for creation-with-upload")
        # the same file again (its creator lost the URL): resume that upload, do not start over
        info = self.store.find(request["vehicle"], bundle, path, length, expected)
        created = info is None
        if info is None:
            info = self.store.create(request["vehicle"], bundle, path, length, expected)
            log.info("%s: created upload %s for %s/%s (%d bytes)", info.vehicle, info.id, bundle, path, length)
        headers = {"Location": f"/files/{info.id}"}
        if with_body and info.offset == 0:         # creation-with-upload; a body for an upload under way is ignored
            try:
                await self._append(request, info, 0)
            except Refused as e:
                if e.status != tus.STATUS_CHECKSUM_MISMATCH:
                    if created:                    # refused as a whole (413...): leave nothing behind
                        self.store.delete(info)
                    raise
                # created, but the data was bad: say where to send it again
                return web.json_response({"error": str(e)}, status=e.status, headers={**headers, **self._upload_headers(info)})
        return web.Response(status=201, headers={**headers, **self._upload_headers(info)})

    def _check_owner(self, bundle: str, vehicle: str) -> None:
        """A bundle is named ``<stamp>_<vehicle>[-n]``: only that vehicle may upload or commit it."""
        if tus.bundle_owner(bundle, self.tokens.vehicles) != vehicle:
            raise Refused(403, f"bundle {bundle} is not named for vehicle {vehicle} "
                               f"(expected <stamp>_{vehicle} or <stamp>_{vehicle}-<n>)")

    def _lookup(self, request: web.Request) -> UploadInfo:
        upload_id = request.match_info["id"]
        if len(upload_id) != 32 or not all(c in "0123456789abcdef" for c in upload_id):
            raise Refused(404, "no such upload")
        return self.store.get(request["vehicle"], upload_id)

    async def head(self, request: web.Request) -> web.Response:
        return web.Response(status=200, headers=self._upload_headers(self._lookup(request)))

    async def patch(self, request: web.Request) -> web.Response:
        info = self._lookup(request)
        if request.content_type != tus.OFFSET_CONTENT_TYPE:
            raise Refused(415, f"Content-Type must be {tus.OFFSET_CONTENT_TYPE}")
        offset = tus.parse_nonneg_int(request.headers.get("Upload-Offset"), "Upload-Offset")
        await self._append(request, info, offset)
        return web.Response(status=204, headers=self._upload_headers(info))

    async def _append(self, request: web.Request, info: UploadInfo, offset: int) -> None:
        """Write the request body at ``offset`` (PATCH, or creation-with-upload)."""
        digest = tus.parse_checksum(request.headers["Upload-Checksum"]) if "Upload-Checksum" in request.headers else None
        if request.content_length is not None and offset + request.content_length > info.length:
            raise Refused(413, f"chunk runs past the declared Upload-Length {info.length}")
        with self.store.writing(info):
            await self.store.append(info, offset, self._body(request), digest)

    @staticmethod
    async def _body(request: web.Request) -> AsyncIterator[bytes]:
        while True:
            try:
                piece = await asyncio.wait_for(request.content.readany(), READ_STALL_S)
            except asyncio.TimeoutError as e:
                raise Refused(408, f"request body stalled for {READ_STALL_S:.0f} s") from e
            if not piece:
                return
            yield piece

    async def delete(self, request: web.Request) -> web.Response:
        info = self._lookup(request)
        if self.store.is_writing(info):
            raise Refused(423, "a PATCH of this upload is in progress")
        self.store.delete(info)
        return web.Response(status=204)

    # ---- bundles -------------------------------------------------------------
    async def commit(self, request: web.Request) -> web.Response:
        bundle = tus.check_bundle_name(request.match_info["name"])
        try:
            body = await request.json()
            manifest_sha = str(body["manifest_sha256"]).lower()
        except (ValueError, KeyError, TypeError) as e:
            raise ProtocolError('commit body must be JSON {"manifest_sha256": "<hex>"}') from e
        if len(manifest_sha) != 64 or any(c not in "0123456789abcdef" for c in manifest_sha):
            raise ProtocolError("manifest_sha256 must be 64 hex digits")
        vehicle = request["vehicle"]
        self._check_owner(bundle, vehicle)
        async with self._commit_locks.setdefault(bundle, asyncio.Lock()):
            busy = self.store.writing_paths(vehicle, bundle)
            if busy:
                raise Refused(423, f"{busy[0]} is still being written")
            result: CommitResult = await commit_bundle(self.store, vehicle, bundle, manifest_sha,
                                                 self.db.delivered_by(bundle))
            await asyncio.get_running_loop().run_in_executor(
                self._db_writer, self._record_received, bundle, vehicle, result.n_files, result.n_bytes, manifest_sha)
        if not result.already_delivered:
            log.info("%s: bundle %s verified and published (%d files, %d bytes)", vehicle, bundle,
                     result.n_files, result.n_bytes)
        # the file table came encoded from the commit's worker (megabytes for a long run)
        return web.Response(text=result.to_json_text(), content_type="application/json")

    async def bundle_uploads(self, request: web.Request) -> web.Response:
        """This vehicle's partial uploads of one bundle: one request tells a resuming client what is here."""
        bundle = tus.check_bundle_name(request.match_info["name"])
        self._check_owner(bundle, request["vehicle"])
        uploads = [{"path": u.path, "url": f"/files/{u.id}", "offset": u.offset, "length": u.length,
                    "sha256": u.expected_sha256}
                   for u in self.store.of_bundle(request["vehicle"], bundle) if not self.store.is_expired(u)]
        return web.json_response({"bundle": bundle, "uploads": uploads})

    async def status(self, request: web.Request) -> web.Response:
        vehicle = request["vehicle"]
        partial = [{"id": u.id, "bundle": u.bundle, "path": u.path, "offset": u.offset, "length": u.length,
                    "expires": _http_date(self.store.expires_at(u))}
                   for u in self.store.of_vehicle(vehicle)]
        counters = self.store.counters.get(vehicle, {})
        # only this vehicle's own figures: another vehicle's activity is none of its business
        return web.json_response({
            "vehicle": vehicle, "bundles": self.db.status(vehicle), "partial": partial,
            "queue": self.db.counts(vehicle),
            "counters": {k: counters.get(k, 0) for k in ("bytes_received", "bytes_discarded", "checksum_mismatches")}})
