"""``rover-upload`` as the systemd timer runs it: --pending over a runs folder, --delete-after-confirm, no network."""
from __future__ import annotations

import json
import subprocess
import sys

from rover.bundle_check import check_bundle
from rover.bundle_lock import BundleLock
from rover.upload.client import BundleUploader
from rover.upload.state import load_state
from test_upload_harness import (REPO, TOKENS, IngestProcess, files_under, free_port, make_bundle,
                                 write_token_file, write_tokens)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.upload", *args, "--quiet"], cwd=REPO,
                          capture_output=True, text=True, timeout=90)


def test_pending_uploads_only_closed_undelivered_bundles_and_deletes_only_after_confirmation(tmp_path):
    runs = tmp_path / "runs"
    done = make_bundle(runs, "rover01", total_mb=0.2, seed=30, stamp="20261214T060000Z")
    todo = make_bundle(runs, "rover01", total_mb=0.2, seed=31, stamp="20261214T070000Z")
    running = make_bundle(runs, "rover01", total_mb=0.2, seed=32, stamp="20261214T080000Z")
    (running / "manifest.json").unlink()                     # still being recorded:
    writer_lock = BundleLock(running)                        # its writer holds the folder lock
    assert writer_lock.try_acquire()
    torn = make_bundle(runs, "rover01", total_mb=0.1, seed=35, stamp="20261214T050000Z")
    (torn / "upload.json").write_text("{")                   # unreadable state: reported, others go on
    tok = write_token_file(tmp_path / "token", "rover01")
    data = tmp_path / "data"
    with IngestProcess(data, write_tokens(tmp_path / "tokens.txt"), None, "--no-worker") as srv:
        BundleUploader(done, srv.url, TOKENS["rover01"]).upload()
        r = _cli(str(runs), "--pending", "--to", srv.url, "--token-file", str(tok), "--delete-after-confirm")
        assert r.returncode == 1 and f"{torn.name}/upload.json: unreadable upload state" in r.stderr
        assert f"delivered {todo.name}" in r.stdout and done.name not in r.stdout and running.name not in r.stdout
        (torn / "upload.json").unlink()
        again = _cli(str(runs), "--pending", "--to", srv.url, "--token-file", str(tok))
        assert again.returncode == 0 and f"delivered {torn.name}" in again.stdout and todo.name not in again.stdout
        third = _cli(str(runs), "--pending", "--to", srv.url, "--token-file", str(tok))
        assert third.returncode == 0 and "nothing to upload" in third.stdout
    assert sorted(p.name for p in (data / "bundles").iterdir()) == sorted([done.name, todo.name, torn.name])
    assert check_bundle(data / "bundles" / todo.name) == []
    # deleted locally only after confirmation; the receipt stays
    assert sorted(p.name for p in todo.iterdir()) == ["manifest.json", "upload.json"]
    st = load_state(todo)
    assert st.delivered and set(st.confirmed) == set(json.loads((todo / "manifest.json").read_text())["files"])
    assert (done / "frames").is_dir()                         # not asked to delete: kept
    assert load_state(running) is None and (running / "frames").is_dir()
    assert not (running / "manifest.json").exists()         # a live run is never repaired
    writer_lock.release()


def test_no_network_is_a_temporary_failure_and_changes_nothing(tmp_path):
    runs = tmp_path / "runs"
    b = make_bundle(runs, "rover01", total_mb=0.1, seed=33)
    tok = write_token_file(tmp_path / "token", "rover01")
    r = _cli(str(runs), "--pending", "--to", f"http://127.0.0.1:{free_port()}", "--token-file", str(tok),
             "--delete-after-confirm")
    assert r.returncode == 75 and "not reachable" in r.stderr
    assert load_state(b) is None and (b / "frames").is_dir()


def test_failed_delivery_deletes_nothing(tmp_path):
    b = make_bundle(tmp_path / "runs", "rover01", total_mb=0.1, seed=34)
    before = files_under(b)
    bad = tmp_path / "bad"
    bad.write_text("wrong-token-for-this-server")
    with IngestProcess(tmp_path / "data", write_tokens(tmp_path / "tokens.txt"), None, "--no-worker") as srv:
        r = _cli(str(b), "--to", srv.url, "--token-file", str(bad), "--delete-after-confirm", "--max-failures", "2")
    assert r.returncode == 1 and "401" in r.stderr
    assert files_under(b) == before
