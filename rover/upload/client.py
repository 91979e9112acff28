"""The vehicle's upload client: one tus upload per bundle file, then a verified commit.

:class:`BundleUploader` sends every file the manifest lists plus ``manifest.json``
itself, in chunks that each carry an ``Upload-Checksum`` (sha256). After any failure it
asks the server for the offset (HEAD) and goes on from there, so an interruption costs at
most the chunk in flight. The bundle counts as delivered only when the commit answer
carries, for every manifest file, the sha256 the manifest promises; only then is
``upload.json`` set to ``delivered`` (and files deleted, if asked).
"""
from __future__ import annotations

import asyncio
import contextvars
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import aiohttp

from core.bundle import MANIFEST
from core.errors import AuthError, BundleError, UploadError
from core.safepath import open_in
from rover.upload.local import manifest_files
from rover.upload import tus
from rover.upload.state import FileState, UploadState, adopt_server_listing, load_state, save_state, utc_now
from rover.upload.throttle import Backoff, RateLimiter

PIECE_BYTES = 64 * 1024
_BACKOFF: contextvars.ContextVar[Backoff] = contextvars.ContextVar("upload_backoff")
SAVE_PERIOD_S = 0.5
MAX_CHECKSUM_REJECTIONS = 5


class _Transient(Exception):
    """A failure worth retrying after a back-off (server restarting, link down, 5xx)."""


class _Gone(_Transient):
    """The server no longer has this upload (expired or removed): create it again."""


@dataclass
class UploadStats:
    bytes_total: int = 0
    bytes_already_on_server: int = 0
    bytes_sent: int = 0            # chunk bytes handed to the socket, re-sends included
    bytes_acked: int = 0           # chunk bytes the server acknowledged
    checksum_rejections: int = 0
    retries: int = 0

    @property
    def bytes_resent(self) -> int:
        """Bytes sent beyond what this process had to deliver (meaningful once delivered)."""
        return max(0, self.bytes_sent - (self.bytes_total - self.bytes_already_on_server))


class BundleUploader:
    def __init__(self, bundle: str | Path, server_url: str, token: str, *, chunk_bytes: int = 4 << 20,
                 bandwidth_bps: float | None = None, max_failures: int = 10, backoff_base_s: float = 0.25,
                 backoff_max_s: float = 30.0, progress: bool = False, sock_read_timeout_s: float = 60.0,
                 parallel: int = 1):
        self.bundle = Path(bundle)
        if not self.bundle.is_dir():
            raise BundleError(f"{self.bundle}: not a bundle folder")
        parts = urlsplit(server_url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise UploadError(f"bad server URL {server_url!r}: expected http(s)://host[:port]")
        self.server_url = server_url.rstrip("/") + "/"
        self.token = token
        if chunk_bytes < 1:
            raise UploadError("chunk size must be positive")
        self.chunk_bytes = chunk_bytes
        self.limiter = RateLimiter(bandwidth_bps)
        if parallel < 1:
            raise UploadError("parallel must be at least 1")
        self.parallel = parallel
        self._backoff_args = (backoff_base_s, backoff_max_s, max_failures)
        self.progress = progress
        self.sock_read_timeout_s = sock_read_timeout_s
        self.stats = UploadStats()
        self._bar = None
        self._offsets: dict[str, int] = {}
        self._held_at_start: dict[str, int] = {}
        self._t_saved = -1e9
        self._with_body = False

    # ---- public --------------------------------------------------------------
    def upload(self) -> UploadState:
        """Deliver the bundle (resuming where the last attempt stopped); the delivered state."""
        return asyncio.run(self.upload_async())

    async def upload_async(self) -> UploadState:
        _BACKOFF.set(Backoff(*self._backoff_args))
        raw, files = manifest_files(self.bundle)
        man_sha = hashlib.sha256(raw).hexdigest()
        st = load_state(self.bundle)
        if st is not None and st.delivered and st.server == self.server_url and st.manifest_sha256 == man_sha:
            return st
        if st is None or st.server != self.server_url or st.manifest_sha256 != man_sha or st.delivered:
            st = UploadState(server=self.server_url, manifest_sha256=man_sha, started_utc=utc_now())
            # a first attempt sends small files with their creation (one request each); a resumed
            # one creates without data, since the server may hold files whose URL was not saved
            self._with_body = True
        order = sorted(files) + [MANIFEST]
        sizes = {rel: files[rel]["bytes"] for rel in files} | {MANIFEST: len(raw)}
        hashes = {rel: str(files[rel].get("sha256", "")).lower() for rel in files} | {MANIFEST: man_sha}
        self.stats.bytes_total = sum(sizes.values())
        headers = {"Authorization": f"Bearer {self.token}", "Tus-Resumable": tus.TUS_VERSION}
        timeout = aiohttp.ClientTimeout(total=None, sock_connect=10, sock_read=self.sock_read_timeout_s)
        async with aiohttp.ClientSession(headers=headers, timeout=timeout) as http:
            self._open_bar()
            try:
                # the server may hold this very bundle already (state lost, or killed before saving
                # the confirmation): then it confirms without a byte sent
                if not await self._retrying(self._commit, http, st, files, True):
                    return st
                self._save(st, force=True)          # from now on a later run knows it resumes
                if not self._with_body:
                    await self._retrying(self._reconcile, http, st, sizes, hashes)
                for _round in range(3):
                    await self._send_all(http, st, order, sizes, hashes)
                    missing = await self._retrying(self._commit, http, st, files)
                    if not missing:
                        return st
                    for rel in missing:            # expired on the server meanwhile: send again
                        st.files.pop(rel, None)
                        self.stats.bytes_already_on_server -= self._held_at_start.pop(rel, 0)
                        self._offsets.pop(rel, None)
                    self._save(st, force=True)
                raise UploadError(f"{self.bundle.name}: server keeps reporting files missing: {', '.join(missing[:5])}")
            finally:
                if not st.delivered and st.files:
                    self._save(st, force=True)
                if self._bar is not None:
                    self._bar.close()

    async def _reconcile(self, http: aiohttp.ClientSession, st: UploadState, sizes: dict[str, int],
                         hashes: dict[str, str]) -> None:
        """Resuming: take the server's list of this bundle's uploads as the truth.

        Files the server has get their URL (also those whose URL was never saved), files it
        lacks lose theirs; after that the server is known to hold nothing else, so small
        files may travel with their creation again.
        """
        url = urljoin(self.server_url, f"bundles/{self.bundle.name}/uploads")
        async with http.get(url) as resp:
            text = await resp.text()
            if resp.status in (404, 405):
                return                              # a server without the listing: HEAD each URL instead
            self._check_status(resp, f"list uploads of {self.bundle.name}", text)
            listed = _json_or_empty(text).get("uploads") or []
        adopt_server_listing(st, listed, sizes, hashes, self.server_url)
        self._save(st, force=True)
        self._with_body = True

    async def _send_all(self, http: aiohttp.ClientSession, st: UploadState, order: list[str],
                        sizes: dict[str, int], hashes: dict[str, str]) -> None:
        """Send every file, ``parallel`` at a time (each sender with its own back-off)."""
        pending = list(reversed(order))

        async def sender() -> None:
            _BACKOFF.set(Backoff(*self._backoff_args))
            while pending:
                rel = pending.pop()
                await self._retrying(self._send_file, http, st, rel, sizes[rel], hashes[rel])

        tasks = [asyncio.create_task(sender()) for _ in range(min(self.parallel, len(order)))]
        try:
            await asyncio.gather(*tasks)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    # ---- retries -------------------------------------------------------------
    @property
    def backoff(self) -> Backoff:
        """The back-off of the calling task (one per parallel sender)."""
        return _BACKOFF.get()

    async def _retrying(self, op, *args):
        while True:
            try:
                return await op(*args)
            except (_Transient, aiohttp.ClientError, asyncio.TimeoutError, ConnectionError) as e:
                if isinstance(e, UploadError):
                    raise
                self._with_body = False     # the server may hold what we just sent: ask first
                if self.backoff.exhausted:
                    raise UploadError(f"{self.bundle.name}: giving up after {self.backoff.failures} "
                                      f"failed attempts in a row: {e}") from e
                self.stats.retries += 1
                await self.backoff.wait()

    def _check_status(self, resp: aiohttp.ClientResponse, what: str, text: str = "") -> None:
        s = resp.status
        text = str(_json_or_empty(text).get("error") or text[:200])
        if s == 401:
            raise AuthError(f"{what}: the server refused the token ({s})")
        if s == 403:
            raise AuthError(f"{what}: not allowed for this vehicle's token (403): {text}")
        if s in (404, 410):
            raise _Gone()
        if s == 507:
            raise UploadError(f"{what}: server storage full (507 Insufficient Storage): {text}; "
                              "the bundle stays here and resumes later")
        if s in (408, 423, 429) or s >= 500:
            raise _Transient(f"{what}: server answered {s}")
        if s >= 400:
            raise UploadError(f"{what}: server refused with {s}: {text}")

    # ---- one file ------------------------------------------------------------
    async def _send_file(self, http: aiohttp.ClientSession, st: UploadState, rel: str, length: int,
                         sha256: str) -> None:
        fs = st.files.get(rel)
        if fs is not None and fs.done:
            self._known(rel, length, first_look=True)
            return
        offset = None
        if fs is not None and fs.url:
            try:
                offset = await self._head(http, fs.url, rel)
            except _Gone:
                fs = None
        if fs is None or not fs.url:
            body = None
            if self._with_body and length <= self.chunk_bytes:
                with open_in(self.bundle, rel) as fh:
                    body = fh.read(length)
            url, offset = await self._create(http, rel, length, sha256, body)
            fs = FileState(url=url, bytes=length)
            st.files[rel] = fs
            self._save(st)
            if body is not None:
                self._known(rel, 0, first_look=True)
                self.stats.bytes_acked += offset
                if offset == length:
                    self.backoff.reset()
        self._known(rel, offset, first_look=True)
        rejected = 0
        with open_in(self.bundle, rel) as fh:
            while offset < length:
                fh.seek(offset)
                chunk = fh.read(min(self.chunk_bytes, length - offset))
                try:
                    offset = await self._patch(http, fs.url, rel, offset, chunk)
                except _Gone:
                    st.files.pop(rel, None)
                    self._save(st)
                    raise _Transient(f"{rel}: upload vanished on the server")
                except _ChecksumRejected:
                    self.stats.checksum_rejections += 1
                    rejected += 1
                    if rejected >= MAX_CHECKSUM_REJECTIONS:
                        raise UploadError(f"send {rel}: the server rejected the checksum of the chunk at "
                                          f"{offset} {rejected} times in a row: the link corrupts data")
                    offset = await self._head(http, fs.url, rel)
                    continue
                self.stats.bytes_acked += len(chunk)
                self._known(rel, offset)
                self.backoff.reset()
                rejected = 0
        fs.done = True
        self._save(st)

    def _save(self, st: UploadState, force: bool = False) -> None:
        """Persist upload.json, at most every SAVE_PERIOD_S unless forced.

        Rewriting it after every small file would cost O(files^2); a URL not yet saved when
        the process dies is not lost work: creating the same file again (same path, length
        and sha256) gets the existing upload and its offset back from the server.
        """
        now = time.monotonic()
        if force or now - self._t_saved >= SAVE_PERIOD_S:
            save_state(self.bundle, st)
            self._t_saved = now

    def _known(self, rel: str, offset: int, first_look: bool = False) -> None:
        """Record that the server holds ``offset`` bytes of ``rel``; moves the progress bar."""
        if first_look and rel not in self._offsets:
            self.stats.bytes_already_on_server += offset
            self._held_at_start[rel] = offset
        delta = offset - self._offsets.get(rel, 0)
        self._offsets[rel] = offset
        if self._bar is not None and delta > 0:
            self._bar.update(delta)

    async def _create(self, http: aiohttp.ClientSession, rel: str, length: int, sha256: str,
                      body: bytes | None = None) -> tuple[str, int]:
        """URL of a new upload (or of the server's existing one for this very file) and its offset.

        With ``body`` (the whole file), the data travels in the creation request itself.
        """
        headers = {"Upload-Length": str(length), "Upload-Metadata": tus.encode_metadata(
            {"bundle": self.bundle.name, "path": rel, "sha256": sha256})}
        data = None
        if body:
            headers |= {"Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Checksum": tus.checksum_header(body),
                        "Content-Length": str(len(body))}
            data = self._paced(body)
        async with http.post(urljoin(self.server_url, "files/"), headers=headers, data=data) as resp:
            text = await resp.text()
            if resp.status == tus.STATUS_CHECKSUM_MISMATCH and resp.headers.get("Location"):
                self.stats.checksum_rejections += 1          # created; the data goes again by PATCH
                return urljoin(self.server_url, resp.headers["Location"]), 0
            if resp.status in (404, 410):
                raise UploadError(f"{rel}: the server has no tus endpoint at {self.server_url}files/")
            self._check_status(resp, f"create {rel}", text)
            loc = resp.headers.get("Location")
            if resp.status != 201 or not loc:
                raise UploadError(f"create {rel}: expected 201 with a Location, got {resp.status}")
            try:
                offset = tus.parse_nonneg_int(resp.headers.get("Upload-Offset", "0"), "Upload-Offset")
            except ValueError as e:
                raise UploadError(f"create {rel}: {e}") from e
            return urljoin(self.server_url, loc), offset

    async def _head(self, http: aiohttp.ClientSession, url: str, rel: str) -> int:
        async with http.head(url) as resp:
            self._check_status(resp, f"offset of {rel}")
            try:
                return tus.parse_nonneg_int(resp.headers.get("Upload-Offset"), "Upload-Offset")
            except ValueError as e:
                raise UploadError(f"offset of {rel}: {e}") from e

    async def _patch(self, http: aiohttp.ClientSession, url: str, rel: str, offset: int, chunk: bytes) -> int:
        headers = {"Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Offset": str(offset),
                   "Upload-Checksum": tus.checksum_header(chunk), "Content-Length": str(len(chunk))}
        async with http.patch(url, headers=headers, data=self._paced(chunk)) as resp:
            text = await resp.text()
            if resp.status == tus.STATUS_CHECKSUM_MISMATCH:
                raise _ChecksumRejected()
            if resp.status == 409:              # offsets disagree: ask the server where it is
                raise _Transient(f"{rel}: offset conflict at {offset}")
            self._check_status(resp, f"send {rel}", text)
            new = tus.parse_nonneg_int(resp.headers.get("Upload-Offset"), "Upload-Offset")
        if new != offset + len(chunk):
            raise UploadError(f"send {rel}: server acknowledged offset {new}, expected {offset + len(chunk)}")
        return new

    async def _paced(self, chunk: bytes):
        view = memoryview(chunk)
        for i in range(0, len(chunk), PIECE_BYTES):
            piece = view[i:i + PIECE_BYTES]
            await self.limiter.take(len(piece))
            self.stats.bytes_sent += len(piece)
            yield bytes(piece)

    # ---- commit --------------------------------------------------------------
    async def _commit(self, http: aiohttp.ClientSession, st: UploadState, files: dict[str, dict],
                      probe: bool = False) -> list[str]:
        """Ask the server to verify and publish; the files it still misses (empty = delivered)."""
        url = urljoin(self.server_url, f"bundles/{self.bundle.name}/commit")
        # the server fsyncs and hashes the whole bundle before it answers: allow for a big one
        timeout = aiohttp.ClientTimeout(total=None, sock_connect=10, sock_read=max(600.0, self.sock_read_timeout_s))
        async with http.post(url, json={"manifest_sha256": st.manifest_sha256}, timeout=timeout) as resp:
            text = await resp.text()
            if resp.status == 409:
                body = _json_or_empty(text)
                if probe and (body.get("missing") or body.get("mismatched")):
                    return ["*"]
                if body.get("mismatched"):
                    raise UploadError(f"{self.bundle.name}: the server received files that do not match the "
                                      f"manifest: {', '.join(body['mismatched'][:5])} (run `rover bundle check`)")
                if body.get("missing"):
                    return list(body["missing"])
                raise UploadError(f"commit {self.bundle.name}: {body.get('error', text)}")
            if resp.status in (404, 410):
                raise UploadError(f"commit {self.bundle.name}: the server has no bundle endpoint at {url}")
            self._check_status(resp, f"commit {self.bundle.name}", text)
            body = _json_or_empty(text)
        confirmed = body.get("files") if isinstance(body.get("files"), dict) else {}
        wrong = [rel for rel, e in files.items() if (confirmed.get(rel) or {}).get("sha256") != e["sha256"]]
        if not body.get("verified") or wrong:
            raise UploadError(f"{self.bundle.name}: the server did not confirm the sha256 of "
                              f"{len(wrong)} file(s), e.g. {', '.join(wrong[:3])}; not marked delivered")
        st.state = "delivered"
        st.delivered_utc = utc_now()
        st.confirmed = {rel: confirmed[rel]["sha256"] for rel in files}
        save_state(self.bundle, st, durable=True)
        return []

    # ---- progress ------------------------------------------------------------
    def _open_bar(self) -> None:
        if self.progress:
            from tqdm import tqdm
            self._bar = tqdm(total=self.stats.bytes_total, unit="B", unit_scale=True, desc=self.bundle.name)


class _ChecksumRejected(Exception):
    """The server discarded a chunk whose Upload-Checksum did not match (status 460)."""


def _json_or_empty(text: str) -> dict:
    try:
        v = json.loads(text)
    except ValueError:
        return {}
    return v if isinstance(v, dict) else {}
