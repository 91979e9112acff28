"""rover-upload --pending repairs a bundle whose writer died before its manifest (issue 15,
item 5): before, such a bundle was skipped as 'still being written' forever."""
from __future__ import annotations

from rover.bundle_check import check_bundle
from rover.upload.state import load_state
from test_upload_cli import _cli
from test_upload_harness import IngestProcess, make_bundle, write_token_file, write_tokens


def test_pending_repairs_and_delivers_a_bundle_left_without_manifest(tmp_path):
    runs = tmp_path / "runs"
    dead = make_bundle(runs, "rover01", total_mb=0.1, seed=40, stamp="20261214T090000Z")
    (dead / "manifest.json").unlink()               # the daemon was killed before closing
    (dead / "frames.csv").open("a").write("99,123,frames/0")   # and left a torn last line
    tok = write_token_file(tmp_path / "token", "rover01")
    data = tmp_path / "data"
    with IngestProcess(data, write_tokens(tmp_path / "tokens.txt"), None, "--no-worker") as srv:
        r = _cli(str(runs), "--pending", "--to", srv.url, "--token-file", str(tok))
    assert r.returncode == 0, r.stderr
    assert f"repaired abandoned bundle {dead.name}" in r.stderr and "torn last line" in r.stderr
    assert f"delivered {dead.name}" in r.stdout
    assert check_bundle(dead) == [] and load_state(dead).delivered
    assert check_bundle(data / "bundles" / dead.name) == []
