"""Resuming across interruptions: the server killed twice mid-transfer, the client killed mid-transfer.

Real server subprocesses on 127.0.0.1, real files; a bandwidth limit paces the transfer so
the kills land mid-transfer deterministically.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest

from core.bundle import sha256_file
from rover.bundle_check import check_bundle
from rover.upload.client import BundleUploader
from rover.upload.state import load_state
from test_upload_harness import (REPO, TOKENS, IngestProcess, get_json, make_bundle, write_token_file,
                                 write_tokens)

CHUNK = 128 * 1024


@pytest.fixture(scope="module")
def bundle20(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("bundle20"), "rover01", total_mb=20.0, seed=1)


def _wait_for(cond, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _assert_delivered_identical(local, server_bundle):
    man = json.loads((local / "manifest.json").read_text())
    assert check_bundle(server_bundle) == []
    for rel, entry in man["files"].items():
        assert sha256_file(server_bundle / rel) == entry["sha256"], rel
    assert (server_bundle / "manifest.json").read_bytes() == (local / "manifest.json").read_bytes()
    assert not (server_bundle / "upload.json").exists()


def test_server_killed_twice_mid_transfer_completes_resending_at_most_a_chunk_each(tmp_path, bundle20):
    tokens = write_tokens(tmp_path / "tokens.txt")
    srv = IngestProcess(tmp_path / "data", tokens, None, "--no-worker").start()
    up = BundleUploader(bundle20, srv.url, TOKENS["rover01"], chunk_bytes=CHUNK, bandwidth_bps=10e6,
                        backoff_base_s=0.05, backoff_max_s=1.0, max_failures=30)
    result = {}

    def run():
        try:
            result["state"] = up.upload()
        except Exception as e:          # surfaced by the assertion below
            result["error"] = e

    th = threading.Thread(target=run)
    th.start()
    try:
        total = 20 << 20
        for fraction in (0.3, 0.65):
            _wait_for(lambda: up.stats.bytes_sent >= fraction * total, 120, f"{fraction:.0%} sent")
            srv.kill()
            srv.start()
        th.join(60)
        assert not th.is_alive()
        assert "error" not in result, result.get("error")
        assert result["state"].delivered
    finally:
        srv.stop()
    s = up.stats
    assert s.retries >= 2                          # both interruptions were felt
    assert s.bytes_resent <= 2 * CHUNK, s
    assert s.bytes_sent >= s.bytes_total
    _assert_delivered_identical(bundle20, tmp_path / "data" / "bundles" / bundle20.name)
    st = load_state(bundle20)
    assert st.delivered and st.confirmed == {k: v["sha256"] for k, v in
                                             json.loads((bundle20 / "manifest.json").read_text())["files"].items()}
    assert list((tmp_path / "data" / "partial").iterdir()) == []
    (bundle20 / "upload.json").unlink()            # the module's bundle serves other tests


def test_client_killed_mid_transfer_resumes_without_resending(tmp_path):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=6.0, seed=2)
    tokens = write_tokens(tmp_path / "tokens.txt")
    tok = write_token_file(tmp_path / "token", "rover01")
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        argv = [sys.executable, "-m", "tools.upload", str(bundle), "--to", srv.url, "--token-file", str(tok),
                "--chunk-mb", str(CHUNK / (1 << 20)), "--quiet"]
        first = subprocess.Popen(argv + ["--bandwidth-kbps", str(4e6 * 8 / 1000)], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def on_server() -> int:
            return sum(p["offset"] for p in get_json(srv.url + "/status", TOKENS["rover01"])[1]["partial"])
        _wait_for(lambda: on_server() >= 2 << 20, 120, "2 MB on the server")
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        held = on_server()
        st = load_state(bundle)
        assert st is not None and not st.delivered and st.files    # URLs persisted for the resume

        second = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert second.returncode == 0, second.stderr
        stats = dict(kv.split("=") for kv in second.stdout.split(";")[1].split() if "=" in kv)
        assert int(stats["already_on_server"]) == held
        assert int(stats["resent_bytes"]) == 0
        assert int(stats["sent_bytes"]) == int(stats["total_bytes"]) - held
        _, status = get_json(srv.url + "/status", TOKENS["rover01"])
        assert status["counters"]["bytes_discarded"] <= CHUNK     # the torn chunk of the killed client
        assert [b["bundle"] for b in status["bundles"]] == [bundle.name]
    _assert_delivered_identical(bundle, tmp_path / "data" / "bundles" / bundle.name)
    assert load_state(bundle).delivered


def test_delivered_bundle_is_not_sent_again(tmp_path):
    bundle = make_bundle(tmp_path, "rover01", total_mb=0.5, seed=3)
    tokens = write_tokens(tmp_path / "tokens.txt")
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        BundleUploader(bundle, srv.url, TOKENS["rover01"]).upload()
        again = BundleUploader(bundle, srv.url, TOKENS["rover01"])
        assert again.upload().delivered
        assert again.stats.bytes_sent == 0
        # upload state lost (e.g. the SD card restored): the server recognises the bundle and confirms it
        (bundle / "upload.json").unlink()
        third = BundleUploader(bundle, srv.url, TOKENS["rover01"])
        assert third.upload().delivered
        assert third.stats.bytes_sent == 0
        assert load_state(bundle).confirmed == {k: v["sha256"] for k, v in
                                                json.loads((bundle / "manifest.json").read_text())["files"].items()}


def test_uploads_expired_on_the_server_are_sent_again(tmp_path):
    bundle = make_bundle(tmp_path / "runs", "rover01", total_mb=3.0, seed=24)
    tokens = write_tokens(tmp_path / "tokens.txt")
    tok = write_token_file(tmp_path / "token", "rover01")
    data = tmp_path / "data"
    srv = IngestProcess(data, tokens, None, "--no-worker", "--expire-hours", str(0.5 / 3600)).start()
    try:
        argv = [sys.executable, "-m", "tools.upload", str(bundle), "--to", srv.url, "--token-file", str(tok),
                "--chunk-mb", str(CHUNK / (1 << 20)), "--quiet", "--bandwidth-kbps", str(3e6 * 8 / 1000)]
        first = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for(lambda: len(load_state(bundle).files if (bundle / "upload.json").exists() else {}) >= 5
                  and sum(1 for f in load_state(bundle).files.values() if f.done) >= 3, 120, "some files done")
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        srv.stop()
        time.sleep(0.6)
        srv.start()                       # start-up removes the expired partial uploads
        assert list((data / "partial").iterdir()) == []
        # the re-send runs against the usual expiry: at 0.5 s, a starved machine would see the
        # new uploads expire between their chunks
        srv.stop()
        srv = IngestProcess(data, tokens, None, "--no-worker").start()
        up = BundleUploader(bundle, srv.url, TOKENS["rover01"], chunk_bytes=CHUNK)
        assert up.upload().delivered
        assert up.stats.bytes_already_on_server == 0 and up.stats.bytes_sent == up.stats.bytes_total
    finally:
        srv.stop()
    _assert_delivered_identical(bundle, data / "bundles" / bundle.name)


def test_committed_but_not_recorded_is_confirmed_without_resending(tmp_path):
    """The client died after the server published the bundle but before upload.json said so."""
    bundle = make_bundle(tmp_path, "rover01", total_mb=0.5, seed=25)
    tokens = write_tokens(tmp_path / "tokens.txt")
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        BundleUploader(bundle, srv.url, TOKENS["rover01"]).upload()
        st = json.loads((bundle / "upload.json").read_text())
        st.update(state="uploading", delivered_utc=None, confirmed={})
        (bundle / "upload.json").write_text(json.dumps(st))
        again = BundleUploader(bundle, srv.url, TOKENS["rover01"])
        assert again.upload().delivered and again.stats.bytes_sent == 0
        assert len(load_state(bundle).confirmed) == len(json.loads((bundle / "manifest.json").read_text())["files"])


def test_parallel_senders_survive_a_server_kill_within_one_chunk_each(tmp_path):
    bundle = make_bundle(tmp_path, "rover01", total_mb=6.0, seed=27)
    tokens = write_tokens(tmp_path / "tokens.txt")
    srv = IngestProcess(tmp_path / "data", tokens, None, "--no-worker").start()
    up = BundleUploader(bundle, srv.url, TOKENS["rover01"], chunk_bytes=CHUNK, bandwidth_bps=6e6, parallel=4,
                        backoff_base_s=0.05, backoff_max_s=1.0, max_failures=30)
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("state", up.upload()))
    th.start()
    try:
        _wait_for(lambda: up.stats.bytes_sent >= 3 << 20, 120, "half sent")
        srv.kill()
        srv.start()
        th.join(60)
        assert result["state"].delivered
    finally:
        srv.stop()
    assert up.stats.retries >= 1 and up.stats.bytes_resent <= 4 * CHUNK
    _assert_delivered_identical(bundle, tmp_path / "data" / "bundles" / bundle.name)
