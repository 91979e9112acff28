"""The ingest server's tus surface, request by request, against the real server on 127.0.0.1.

Every refusal case: missing tus version, missing/wrong token, path traversal, oversize,
malformed headers and bodies, other vehicles' uploads; and partial uploads surviving a
restart, then expiring.
"""
from __future__ import annotations

import base64
import hashlib
import http.client
import json
import time

import pytest

from rover.upload import tus
from test_upload_harness import TOKENS, IngestProcess, files_under, write_tokens

MB = 1 << 20


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ingest")
    with IngestProcess(tmp / "data", write_tokens(tmp / "tokens.txt"), None, "--no-worker",
                       "--max-bundle-mb", "1") as srv:
        yield srv


def request(srv, method, path, headers=None, body=None, vehicle="rover01", tus_header=True):
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=60)
    h = dict(headers or {})
    if vehicle:
        h.setdefault("Authorization", f"Bearer {TOKENS[vehicle]}")
    if tus_header:
        h.setdefault("Tus-Resumable", tus.TUS_VERSION)
    conn.request(method, path, body=body, headers=h)
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    return resp, data


def meta(bundle="20261214T060000Z_rover01", path="frames/000000.jpg"):
    return tus.encode_metadata({"bundle": bundle, "path": path})


def create(srv, length=1000, **kw):
    resp, _ = request(srv, "POST", "/files/", {"Upload-Length": str(length), "Upload-Metadata": meta(**kw)})
    assert resp.status == 201, resp.status
    return resp.getheader("Location")


def patch(srv, url, offset, body, vehicle="rover01", checksum=True, **extra):
    h = {"Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Offset": str(offset), **extra}
    if checksum:
        h["Upload-Checksum"] = tus.checksum_header(body)
    return request(srv, "PATCH", url, h, body, vehicle=vehicle)


def test_options_advertises_tus_and_checksum_without_a_token(server):
    resp, _ = request(server, "OPTIONS", "/files/", vehicle=None, tus_header=False)
    assert resp.status == 204
    assert resp.getheader("Tus-Version") == "1.0.0"
    assert set(resp.getheader("Tus-Extension").split(",")) >= {"creation", "checksum", "termination", "expiration"}
    assert resp.getheader("Tus-Checksum-Algorithm") == "sha256"
    assert int(resp.getheader("Tus-Max-Size")) == MB


def test_missing_tus_version_is_412(server):
    resp, _ = request(server, "POST", "/files/", {"Upload-Length": "10", "Upload-Metadata": meta()}, tus_header=False)
    assert resp.status == 412 and resp.getheader("Tus-Version") == "1.0.0"


@pytest.mark.parametrize("auth", [None, "Bearer wrong-token-0123456789", "Basic cm92ZXIwMTp4", "Bearer "])
def test_missing_or_wrong_token_is_401_and_stores_nothing(server, auth):
    before = files_under(server.data / "partial")
    h = {"Upload-Length": "10", "Upload-Metadata": meta()}
    if auth is not None:
        h["Authorization"] = auth
    resp, _ = request(server, "POST", "/files/", h, vehicle=None)
    assert resp.status == 401 and "Bearer" in resp.getheader("WWW-Authenticate")
    assert files_under(server.data / "partial") == before


@pytest.mark.parametrize("bundle,path", [
    ("20261214T060000Z_rover01", "../../etc/passwd"),
    ("20261214T060000Z_rover01", "/etc/passwd"),
    ("20261214T060000Z_rover01", "frames/../../x"),
    ("20261214T060000Z_rover01", "frames\\..\\x"),
    ("20261214T060000Z_rover01", ".hidden"),
    ("20261214T060000Z_rover01", "frames//x.jpg"),
    ("..", "x"),
    ("a/b", "x"),
    ("", "x"),
])
def test_path_traversal_and_bad_names_are_refused(server, bundle, path):
    before = files_under(server.data / "partial")
    resp, body = request(server, "POST", "/files/", {"Upload-Length": "10", "Upload-Metadata": meta(bundle, path)})
    assert resp.status == 400, body
    assert "bad" in json.loads(body)["error"]
    assert files_under(server.data / "partial") == before


@pytest.mark.parametrize("headers", [
    {"Upload-Metadata": meta()},                                      # no Upload-Length
    {"Upload-Length": "-5", "Upload-Metadata": meta()},
    {"Upload-Length": "12abc", "Upload-Metadata": meta()},
    {"Upload-Length": "10", "Upload-Metadata": "bundle !!notbase64"},
    {"Upload-Length": "10", "Upload-Metadata": "bundle a b c"},
    {"Upload-Length": "10", "Upload-Metadata": tus.encode_metadata({"bundle": "x"})},   # no path
    {"Upload-Defer-Length": "1", "Upload-Metadata": meta()},
])
def test_malformed_creation_is_400(server, headers):
    resp, _ = request(server, "POST", "/files/", headers)
    assert resp.status == 400


def test_oversize_upload_and_bundle_are_413(server):
    resp, _ = request(server, "POST", "/files/", {"Upload-Length": str(MB + 1), "Upload-Metadata": meta()})
    assert resp.status == 413
    create(server, 600_000, bundle="20261214T070000Z_rover01", path="a.bin")
    resp, body = request(server, "POST", "/files/", {"Upload-Length": "600000",
                                                     "Upload-Metadata": meta("20261214T070000Z_rover01", "b.bin")})
    assert resp.status == 413 and b"would exceed" in body


def test_patch_head_and_delete_follow_tus(server):
    url = create(server, 1000, path="frames/000001.jpg")
    resp, _ = request(server, "HEAD", url)
    assert resp.status == 200 and resp.getheader("Upload-Offset") == "0" and resp.getheader("Upload-Length") == "1000"
    assert resp.getheader("Cache-Control") == "no-store" and resp.getheader("Upload-Expires")
    data = bytes(range(256)) * 4
    resp, _ = patch(server, url, 0, data[:600])
    assert resp.status == 204 and resp.getheader("Upload-Offset") == "600"
    assert patch(server, url, 0, data[:10])[0].status == 409                               # stale offset
    assert patch(server, url, 600, data[600:1000], **{"Content-Type": "text/plain"})[0].status == 415
    assert patch(server, url, 600, data[600:1000] + b"extra")[0].status == 413            # past the length
    bad = {"Upload-Checksum": "md5 " + base64.b64encode(hashlib.md5(b"x").digest()).decode()}
    assert patch(server, url, 600, data[600:1000], checksum=False, **bad)[0].status == 400
    assert patch(server, url, 600, data[600:1000], vehicle="rover02")[0].status == 404    # not yours
    assert request(server, "HEAD", url, vehicle="rover02")[0].status == 404
    assert request(server, "HEAD", "/files/../../etc")[0].status == 404
    assert request(server, "HEAD", "/files/0123")[0].status == 404
    resp, _ = patch(server, url, 600, data[600:1000])
    assert resp.status == 204 and resp.getheader("Upload-Offset") == "1000"
    upload_dir = server.data / "partial" / url.rsplit("/", 1)[1]
    assert (upload_dir / "data").read_bytes() == data[:1000]
    assert json.loads((upload_dir / "info.json").read_text())["offset"] == 1000
    assert request(server, "DELETE", url)[0].status == 204
    assert request(server, "HEAD", url)[0].status == 404 and not upload_dir.exists()


def test_commit_refuses_malformed_and_incomplete_bundles(server):
    bundle = "20261214T080000Z_rover01"
    commit = f"/bundles/{bundle}/commit"
    assert request(server, "POST", commit, {"Content-Type": "application/json"}, b"{not json")[0].status == 400
    assert request(server, "POST", commit, {"Content-Type": "application/json"}, b'{"manifest_sha256": "zz"}')[0].status == 400
    assert request(server, "POST", "/bundles/..%2Fx/commit", {}, b"{}")[0].status in (400, 404)
    man = json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover01",
                      "files": {"frames/000000.jpg": {"sha256": "0" * 64, "bytes": 3}}}).encode()
    sha = hashlib.sha256(man).hexdigest()
    body = json.dumps({"manifest_sha256": sha}).encode()
    resp, out = request(server, "POST", commit, {"Content-Type": "application/json"}, body)
    assert resp.status == 409 and json.loads(out)["missing"] == ["manifest.json"]
    url = create(server, len(man), bundle=bundle, path="manifest.json")
    assert patch(server, url, 0, man)[0].status == 204
    resp, out = request(server, "POST", commit, {"Content-Type": "application/json"}, body)
    assert resp.status == 409 and json.loads(out)["missing"] == ["frames/000000.jpg"]
    # a manifest that names a path outside the bundle
    bundle2 = "20261214T090000Z_rover01"
    evil = json.dumps({"format": "rover-bundle", "vehicle": "rover01", "files": {"../../x": {"sha256": "0" * 64, "bytes": 1}}}).encode()
    url = create(server, len(evil), bundle=bundle2, path="manifest.json")
    assert patch(server, url, 0, evil)[0].status == 204
    resp, out = request(server, "POST", f"/bundles/{bundle2}/commit", {"Content-Type": "application/json"},
                        json.dumps({"manifest_sha256": hashlib.sha256(evil).hexdigest()}).encode())
    assert resp.status == 422 and b"bad path" in out
    assert files_under(server.data / "bundles") == []


def test_partial_upload_survives_restart_then_expires(tmp_path):
    tokens = write_tokens(tmp_path / "tokens.txt")
    expire_s = 10.0           # longer than a restart takes on a loaded machine (3 s was not)
    expire_h = expire_s / 3600
    srv = IngestProcess(tmp_path / "data", tokens, None, "--no-worker", "--expire-hours", str(expire_h)).start()
    try:
        url = create(srv, 2000)
        assert patch(srv, url, 0, b"x" * 1200)[0].status == 204
        t_written = time.monotonic()
        srv.kill()
        srv.start()
        resp, _ = request(srv, "HEAD", url)
        assert resp.status == 200 and resp.getheader("Upload-Offset") == "1200"
        time.sleep(max(0.0, t_written + expire_s + 0.5 - time.monotonic()))
        assert request(srv, "HEAD", url)[0].status in (404, 410)
        assert list((tmp_path / "data" / "partial").iterdir()) == []
    finally:
        srv.stop()


def test_creating_the_same_file_again_resumes_the_existing_upload(server):
    sha = hashlib.sha256(b"y" * 500).hexdigest()
    h = {"Upload-Length": "500", "Upload-Metadata": tus.encode_metadata(
        {"bundle": "20261214T100000Z_rover01", "path": "speed.csv", "sha256": sha})}
    resp, _ = request(server, "POST", "/files/", h)
    url = resp.getheader("Location")
    assert patch(server, url, 0, b"y" * 200)[0].status == 204
    again, _ = request(server, "POST", "/files/", h)               # the vehicle lost the URL
    assert again.status == 201 and again.getheader("Location") == url and again.getheader("Upload-Offset") == "200"
    assert request(server, "POST", "/files/", h, vehicle="rover02")[0].getheader("Location") != url
    other = dict(h, **{"Upload-Metadata": tus.encode_metadata(
        {"bundle": "20261214T100000Z_rover01", "path": "speed.csv", "sha256": "1" * 64})})
    assert request(server, "POST", "/files/", other)[0].getheader("Location") != url
    bad = dict(h, **{"Upload-Metadata": tus.encode_metadata({"bundle": "b", "path": "p", "sha256": "xyz"})})
    assert request(server, "POST", "/files/", bad)[0].status == 400


def test_bundle_uploads_listing_shows_only_this_vehicles_uploads(server):
    bundle = "20261214T110000Z_rover01"
    url = create(server, 300, bundle=bundle, path="frames.csv")
    assert patch(server, url, 0, b"z" * 100)[0].status == 204
    resp, body = request(server, "GET", f"/bundles/{bundle}/uploads")
    assert resp.status == 200
    assert json.loads(body)["uploads"] == [{"path": "frames.csv", "url": url, "offset": 100, "length": 300, "sha256": ""}]
    # another vehicle may not even list a bundle named for rover01
    assert request(server, "GET", f"/bundles/{bundle}/uploads", vehicle="rover02")[0].status == 403
    assert request(server, "GET", "/bundles/.x/uploads")[0].status == 400
    assert request(server, "GET", f"/bundles/{bundle}/uploads", vehicle=None)[0].status == 401
