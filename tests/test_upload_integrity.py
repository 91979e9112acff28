"""Integrity and refusal: a chunk corrupted on the wire, wrong tokens, three vehicles at once, disk full.

The corruption is real: a TCP proxy on 127.0.0.1 between client and server flips one byte
inside the body of the first sizeable PATCH.
"""
from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import threading

import pytest

from core.bundle import sha256_file
from rover.bundle_check import check_bundle
from core.errors import AuthError, UploadError
from rover.upload.client import BundleUploader
from rover.upload.state import load_state
from test_upload_harness import (REPO, TOKENS, IngestProcess, files_under, free_port, get_json, make_bundle,
                                 write_token_file, write_tokens)


class CorruptingProxy:
    """Forwards 127.0.0.1:port to the server, flipping one body byte of the first request
    starting with ``method`` whose body is over 1000 bytes."""

    def __init__(self, upstream_port: int, method: bytes = b"PATCH ", limit: int = 1):
        self.upstream_port = upstream_port
        self.method = method
        self.limit = limit
        self.port = free_port()
        self.flipped = 0
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "CorruptingProxy":
        self._thread.start()
        self._ready.wait(10)
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        server = self.loop.run_until_complete(asyncio.start_server(self._handle, "127.0.0.1", self.port))
        self._ready.set()
        self.loop.run_forever()
        server.close()
        pending = asyncio.all_tasks(self.loop)
        for t in pending:
            t.cancel()
        self.loop.run_until_complete(asyncio.gather(*pending, server.wait_closed(), return_exceptions=True))
        self.loop.close()

    async def _handle(self, reader, writer) -> None:
        up_r, up_w = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        await asyncio.gather(self._pipe(reader, up_w, True), self._pipe(up_r, writer, False))

    async def _pipe(self, reader, writer, corrupt: bool) -> None:
        seen = bytearray()
        search_from = 0
        try:
            while data := await reader.read(65536):
                data = bytearray(data)
                if corrupt and self.flipped < self.limit:
                    start = len(seen)
                    seen += data
                    while self.flipped < self.limit:
                        p = seen.find(self.method, search_from)
                        h = seen.find(b"\r\n\r\n", p) if p >= 0 else -1
                        if h < 0:
                            break
                        m = re.search(rb"(?i)content-length:\s*(\d+)", bytes(seen[p:h]))
                        length = int(m.group(1)) if m else 0
                        if length <= 1000:
                            search_from = h + 4 + length
                            continue
                        target = h + 4 + 1000
                        if target >= len(seen):
                            break
                        if target >= start:
                            data[target - start] ^= 0xFF
                            self.flipped += 1
                        search_from = h + 4 + length
                writer.write(bytes(data))
                await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, asyncio.CancelledError):
                pass


@pytest.mark.parametrize("method,chunk", [(b"PATCH ", 64 * 1024), (b"POST /files/", 256 * 1024)],
                         ids=["patch", "creation-with-upload"])
def test_corrupted_chunk_is_rejected_with_460_and_sent_again(tmp_path, method, chunk):
    bundle = make_bundle(tmp_path, "rover01", total_mb=1.0, seed=4)
    tokens = write_tokens(tmp_path / "tokens.txt")
    with (IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv,
          CorruptingProxy(srv.port, method) as proxy):
        up = BundleUploader(bundle, f"http://127.0.0.1:{proxy.port}", TOKENS["rover01"], chunk_bytes=chunk,
                            backoff_base_s=0.05)
        assert up.upload().delivered
        assert proxy.flipped == 1
        assert up.stats.checksum_rejections == 1
        _, status = get_json(srv.url + "/status", TOKENS["rover01"])
        assert status["counters"]["checksum_mismatches"] == 1
        assert 1000 < status["counters"]["bytes_discarded"] <= chunk
    delivered = tmp_path / "data" / "bundles" / bundle.name
    assert check_bundle(delivered) == []
    for rel, e in json.loads((bundle / "manifest.json").read_text())["files"].items():
        assert sha256_file(delivered / rel) == e["sha256"]


def test_a_link_that_corrupts_every_chunk_is_a_clear_error(tmp_path):
    bundle = make_bundle(tmp_path, "rover01", total_mb=0.3, seed=42)
    tokens = write_tokens(tmp_path / "tokens.txt")
    with (IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv,
          CorruptingProxy(srv.port, b"PATCH ", limit=10**9) as proxy):
        up = BundleUploader(bundle, f"http://127.0.0.1:{proxy.port}", TOKENS["rover01"], chunk_bytes=16 * 1024)
        with pytest.raises(UploadError, match="rejected the checksum .* 5 times in a row: the link corrupts data"):
            up.upload()
        assert proxy.flipped == 5 and up.stats.checksum_rejections == 5
    assert files_under(tmp_path / "data" / "bundles") == []
    assert not load_state(bundle).delivered


def test_wrong_or_missing_token_gets_401_and_nothing_is_stored(tmp_path):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=0.3, seed=5)
    tokens = write_tokens(tmp_path / "tokens.txt")
    bad = tmp_path / "bad.token"
    bad.write_text("not-the-token-of-any-vehicle\n")
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        with pytest.raises(AuthError, match="401"):
            BundleUploader(bundle, srv.url, "not-the-token-of-any-vehicle").upload()
        cli = subprocess.run([sys.executable, "-m", "tools.upload", str(bundle), "--to", srv.url,
                              "--token-file", str(bad), "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert cli.returncode == 1 and "refused the token (401)" in cli.stderr
        assert get_json(srv.url + "/status", None)[0] == 401
        assert get_json(srv.url + "/status", "x" + TOKENS["rover01"])[0] == 401
    assert files_under(tmp_path / "data" / "partial") == []
    assert files_under(tmp_path / "data" / "bundles") == []
    assert load_state(bundle) is None                  # nothing recorded locally either


def test_three_vehicles_upload_at_once(tmp_path):
    tokens = write_tokens(tmp_path / "tokens.txt")
    bundles = {v: make_bundle(tmp_path / v, v, total_mb=2.0, seed=10 + i) for i, v in enumerate(TOKENS)}
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        ups = {v: BundleUploader(b, srv.url, TOKENS[v], chunk_bytes=128 * 1024, bandwidth_bps=4e6)
               for v, b in bundles.items()}
        errors: list[BaseException] = []

        def run(up):
            try:
                up.upload()
            except BaseException as e:
                errors.append(e)
        threads = [threading.Thread(target=run, args=(u,)) for u in ups.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert errors == []
        for v, b in bundles.items():
            _, status = get_json(srv.url + "/status", TOKENS[v])
            assert [x["bundle"] for x in status["bundles"]] == [b.name]      # each sees its own only
    for v, b in bundles.items():
        delivered = tmp_path / "data" / "bundles" / b.name
        assert check_bundle(delivered) == []
        assert load_state(b).delivered


def test_server_disk_full_is_a_clear_error_and_nothing_half_visible(tmp_path):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=3.0, seed=6)
    tokens = write_tokens(tmp_path / "tokens.txt")
    tok = write_token_file(tmp_path / "token", "rover01")
    data = tmp_path / "data"
    with IngestProcess(data, tokens, None, "--no-worker", "--max-disk-mb", "1.5") as srv:
        cli = subprocess.run([sys.executable, "-m", "tools.upload", str(bundle), "--to", srv.url,
                              "--token-file", str(tok), "--quiet", "--chunk-mb", "0.25"],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
        assert cli.returncode == 1
        assert "server storage full (507 Insufficient Storage)" in cli.stderr
        assert "quota" in cli.stderr
        _, status = get_json(srv.url + "/status", TOKENS["rover01"])
        assert status["bundles"] == [] and status["partial"]
    assert files_under(data / "bundles") == []
    held = sum(p.stat().st_size for p in files_under(data / "partial") if p.name == "data")
    assert 0 < held <= 1.5 * (1 << 20)
    assert not load_state(bundle).delivered
    # space freed: the upload resumes with what the server kept
    with IngestProcess(data, tokens, srv.port, "--no-worker", "--max-disk-mb", "100") as srv:
        up = BundleUploader(bundle, srv.url, TOKENS["rover01"], chunk_bytes=256 * 1024)
        assert up.upload().delivered
        assert up.stats.bytes_already_on_server == held
    assert check_bundle(data / "bundles" / bundle.name) == []


def test_bad_client_input_is_refused_clearly(tmp_path):
    tokens = write_tokens(tmp_path / "tokens.txt")
    no_manifest = make_bundle(tmp_path, "rover01", total_mb=0.1, seed=7)
    (no_manifest / "manifest.json").unlink()
    with pytest.raises(Exception, match="manifest.json: missing"):
        BundleUploader(no_manifest, "http://127.0.0.1:1", "t").upload()
    with pytest.raises(UploadError, match="bad server URL"):
        BundleUploader(no_manifest, "ftp://x", "t")
    changed = make_bundle(tmp_path / "b", "rover01", total_mb=0.1, seed=8)
    (changed / "frames" / "000000.jpg").write_bytes(b"shorter")
    with pytest.raises(Exception, match="the manifest says"):
        BundleUploader(changed, "http://127.0.0.1:1", "t").upload()
    evil = make_bundle(tmp_path / "e", "rover01", total_mb=0.1, seed=43)
    man = json.loads((evil / "manifest.json").read_text())
    man["files"]["../../etc/passwd"] = {"sha256": "0" * 64, "bytes": 1}
    (evil / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(Exception, match="bad file path '../../etc/passwd'"):
        BundleUploader(evil, "http://127.0.0.1:1", "t").upload()
    # same size, other content: the server refuses to confirm it
    altered = make_bundle(tmp_path / "c", "rover01", total_mb=0.1, seed=9)
    f = altered / "frames" / "000000.jpg"
    raw = bytearray(f.read_bytes())
    raw[100] ^= 1
    f.write_bytes(bytes(raw))
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        with pytest.raises(UploadError, match="do not match the manifest: frames/000000.jpg"):
            BundleUploader(altered, srv.url, TOKENS["rover01"]).upload()
    assert not load_state(altered).delivered
    assert files_under(tmp_path / "data" / "bundles") == []
    (altered / "upload.json").write_text("{torn")
    with pytest.raises(Exception, match="unreadable upload state"):
        BundleUploader(altered, "http://127.0.0.1:1", "t").upload()
    assert (altered / "upload.json").read_text() == "{torn"


@pytest.fixture
def tiny_fs(tmp_path):
    """A real 3 MiB filesystem (tmpfs); needs the right to mount, skipped elsewhere."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a tiny tmpfs here (needs root)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_real_disk_full_mid_chunk_is_507_and_cut_back_to_the_acknowledged_offset(tmp_path, tiny_fs):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=5.0, seed=40)
    tokens = write_tokens(tmp_path / "tokens.txt")
    data = tiny_fs / "data"
    with IngestProcess(data, tokens, None, "--no-worker", "--min-free-mb", "0") as srv:
        with pytest.raises(UploadError, match=r"507 Insufficient Storage\): server disk full: No space left"):
            BundleUploader(bundle, srv.url, TOKENS["rover01"], chunk_bytes=256 * 1024).upload()
    assert files_under(data / "bundles") == []
    uploads = [p for p in (data / "partial").iterdir()]
    assert uploads and all(not p.name.startswith(".") for p in uploads)
    for u in uploads:                  # no torn bytes beyond what was acknowledged
        assert (u / "data").stat().st_size == json.loads((u / "info.json").read_text())["offset"]


def test_free_space_reserve_refuses_before_any_byte_is_stored(tmp_path):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=0.1, seed=41)
    with IngestProcess(tmp_path / "data", write_tokens(tmp_path / "tokens.txt"), None, "--no-worker",
                       "--min-free-mb", "100000000") as srv:
        with pytest.raises(UploadError, match="server disk nearly full"):
            BundleUploader(bundle, srv.url, TOKENS["rover01"]).upload()
    assert files_under(tmp_path / "data" / "partial") == [] and files_under(tmp_path / "data" / "bundles") == []
