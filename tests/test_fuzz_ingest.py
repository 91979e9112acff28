"""Fuzzing (hypothesis) of the tus handlers and the bundle readers (issue 16).

Whatever the bytes, the server answers below 500 and keeps serving; the protocol helpers
return or raise ProtocolError; the bundle readers return or raise BundleError, and
``check_bundle`` returns a list of problems. Derandomized, so CI sees the same examples.
"""
from __future__ import annotations

import http.client
import json
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from core.errors import BundleError, ConfigError, ProtocolError
from rover.upload import tus
from rover.upload.assemble import parse_manifest
from test_upload_harness import TOKENS, IngestProcess, get_json, write_tokens
from vision.hfr.bundle_seeds import DetectionSeeds
from vision.camera_model import CameraModel

FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
header_text = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=120)
b64ish = st.text(st.sampled_from("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/= ,_.-\t"), max_size=80)


@FUZZ
@given(header=st.one_of(header_text, b64ish), name=st.text(max_size=80), path=st.text(max_size=200))
def test_protocol_helpers_return_or_raise_protocol_error(header, name, path):
    for fn in (tus.decode_metadata, tus.parse_checksum, lambda h: tus.parse_nonneg_int(h, "X")):
        try:
            fn(header)
        except ProtocolError:
            pass
    for fn, arg in ((tus.check_bundle_name, name), (tus.check_relative_path, path)):
        try:
            out = fn(arg)
        except ProtocolError:
            continue
        assert "\n" not in out and "\x00" not in out and ".." not in out.split("/")
    assert tus.bundle_owner(name, ["rover01", "rover02"]) in (None, "rover01", "rover02")


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=20))
json_value = st.recursive(json_leaf, lambda c: st.one_of(st.lists(c, max_size=4),
                                                        st.dictionaries(st.text(max_size=12), c, max_size=4)),
                          max_leaves=20)


@FUZZ
@given(files=st.dictionaries(st.text(max_size=30), json_value, max_size=6), vehicle=json_value,
       raw=st.binary(max_size=200))
def test_parse_manifest_refuses_with_a_status(files, vehicle, raw):
    from rover.upload.partial import Refused
    for blob in (json.dumps({"format": "rover-bundle", "vehicle": vehicle, "files": files}).encode(), raw):
        try:
            out = parse_manifest(blob, 1 << 30, "rover01")
        except Refused as e:
            assert 400 <= e.status < 500
            continue
        assert all(tus.check_relative_path(rel) == rel for rel in out)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    with IngestProcess(tmp / "data", write_tokens(tmp / "tokens.txt"), None, "--no-worker",
                       "--max-bundle-mb", "1") as srv:
        yield srv


def _send(srv, method, path, headers, body):
    c = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
    try:
        c.request(method, path, body=body, headers=headers)
        r = c.getresponse()
        r.read()
        return r.status
    finally:
        c.close()


@FUZZ
@given(method=st.sampled_from(["POST", "PATCH", "HEAD", "DELETE", "GET"]),
       target=st.sampled_from(["/files/", "/files/" + "a" * 32, "/bundles/20261215T000000Z_rover01/commit",
                               "/bundles/20261215T000000Z_rover01/uploads", "/status"]),
       length=st.one_of(header_text, st.integers(-5, 1 << 21).map(str)),
       offset=st.one_of(header_text, st.integers(-5, 1 << 21).map(str)),
       metadata=st.one_of(b64ish, st.dictionaries(st.sampled_from(["bundle", "path", "sha256", "x"]),
                                                  st.text(max_size=40), max_size=4).map(
           lambda d: tus.encode_metadata(d))),
       checksum=st.one_of(st.none(), header_text, st.binary(max_size=8).map(tus.checksum_header)),
       ctype=st.sampled_from([tus.OFFSET_CONTENT_TYPE, "application/json", "text/plain", ""]),
       body=st.binary(max_size=300))
def test_tus_handlers_never_fail_inside(server, method, target, length, offset, metadata, checksum, ctype, body):
    h = {"Authorization": f"Bearer {TOKENS['rover01']}", "Tus-Resumable": tus.TUS_VERSION,
         "Upload-Length": length, "Upload-Offset": offset, "Upload-Metadata": metadata}
    if checksum is not None:
        h["Upload-Checksum"] = checksum
    if ctype:
        h["Content-Type"] = ctype
    status = _send(server, method, target, h, body if method in ("POST", "PATCH") else None)
    assert status < 500, (method, target, h)


def test_the_fuzzed_server_still_serves(server):
    assert get_json(server.url + "/status", TOKENS["rover01"])[0] == 200


csv_cell = st.one_of(st.integers(-10, 10**19).map(str), st.floats().map(repr), st.text(max_size=12))
csv_text = st.lists(st.lists(csv_cell, min_size=1, max_size=4).map(",".join), max_size=6).map("\n".join)
yaml_text = st.one_of(st.text(max_size=200), st.sampled_from([
    "width: .nan\nheight: 2\n", "a: &a [1, *a]\n", "[1, 2", "K: [[1e400]]\n", "!!python/object:os.system x\n"]))


@FUZZ
@given(frames=csv_text, speed=csv_text, pose=st.one_of(st.none(), csv_text), camera=yaml_text,
       events=st.text(max_size=120), manifest=st.one_of(st.text(max_size=80), json_value.map(json.dumps)),
       detections=st.lists(st.one_of(json_value.map(json.dumps), st.text(max_size=40)), max_size=4))
def test_bundle_readers_return_or_raise_bundle_error(frames, speed, pose, camera, events, manifest, detections):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "b"
        (root / "frames").mkdir(parents=True)
        (root / "frames.csv").write_text("index,t_ns,file\n" + frames + "\n")
        (root / "speed.csv").write_text("t_ns,speed_mps,distance_m\n" + speed + "\n")
        if pose is not None:
            (root / "pose.csv").write_text("t_ns,x_m,y_m,heading_rad,cam_tilt_deg\n" + pose + "\n")
        (root / "camera.yaml").write_text(camera)
        (root / "events.jsonl").write_text(events)
        (root / "manifest.json").write_text(manifest)
        (root / "detections.jsonl").write_text("\n".join(detections))
        assert isinstance(check_bundle(root), list)
        rd = BundleReader(root)
        for read in (rd.frames, rd.speed, rd.pose, lambda: CameraModel.load(rd.camera_yaml), rd.events, rd.manifest):
            try:
                read()
            except (BundleError, ConfigError):
                pass
        try:
            DetectionSeeds.load(root / "detections.jsonl")
        except BundleError:
            pass
