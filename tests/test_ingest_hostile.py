"""The ingest server against hostile clients (issue 16), on 127.0.0.1 against the real server.

Idle and slow-header connections, one vehicle reaching for another's bundle names or
reserving the whole disk, empty PATCHes renewing expiry, malformed manifests.
"""
from __future__ import annotations

import hashlib
import json
import resource
import select
import socket
import subprocess
import sys
import time

import pytest

from rover.upload import tus
from test_ingest_protocol import request
from test_upload_harness import REPO, TOKENS, IngestProcess, get_json, write_tokens

MB = 1 << 20


class LimitedIngest(IngestProcess):
    """rover-ingest with its file-descriptor limit lowered (soft and hard), as on a small server."""

    def __init__(self, *a, nofile: int = 400, **kw):
        super().__init__(*a, **kw)
        self.nofile = nofile

    def start(self, timeout_s: float = 90.0) -> "LimitedIngest":
        argv = [sys.executable, "-m", "tools.ingest", "--data", str(self.data), "--host", "127.0.0.1",
                "--port", str(self.port), "--tokens", str(self.tokens), *self.extra]
        n = self.nofile
        self.proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (n, n)))
        line = self.proc.stdout.readline()
        if "listening" not in line:
            self.proc.kill()
            raise RuntimeError(f"rover-ingest did not start: {line!r} {self.proc.stderr.read()}")
        return self


def _idle_sockets(port: int, n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", port))
        out.append(s)
    return out


def test_idle_connections_beyond_the_descriptor_limit_leave_a_vehicle_served(tmp_path):
    with LimitedIngest(tmp_path / "data", write_tokens(tmp_path / "tokens.txt"), None, "--no-worker",
                       nofile=200) as srv:
        socks = _idle_sockets(srv.port, 600)
        try:
            time.sleep(2.5)      # let the server accept what it can (dropped SYNs come again after 1 s)
            status, body = get_json(srv.url + "/status", TOKENS["rover01"])
            assert status == 200 and body["vehicle"] == "rover01"
        finally:
            for s in socks:
                s.close()


def _closed_by_peer(s: socket.socket) -> bool:
    r, _, _ = select.select([s], [], [], 0)
    if not r:
        return False
    try:
        return s.recv(4096) == b""
    except ConnectionError:
        return True


def test_slow_header_and_silent_connections_are_closed(tmp_path):
    with IngestProcess(tmp_path / "data", write_tokens(tmp_path / "tokens.txt"), None, "--no-worker",
                       "--header-timeout-s", "0.5") as srv:
        silent = socket.create_connection(("127.0.0.1", srv.port))
        slow = socket.create_connection(("127.0.0.1", srv.port))
        slow.sendall(b"GET /status HTTP/1.1\r\nHost: x\r\n")
        slow_closed = silent_closed = False
        try:
            for i in range(100):          # one header line every 0.2 s, for at most 20 s
                try:
                    slow.sendall(f"X-Drip-{i}: {i}\r\n".encode())
                except OSError:
                    slow_closed = True
                slow_closed = slow_closed or _closed_by_peer(slow)
                silent_closed = silent_closed or _closed_by_peer(silent)
                if slow_closed and silent_closed:
                    break
                time.sleep(0.2)
        finally:
            slow.close()
            silent.close()
        assert slow_closed and silent_closed
        # a well-behaved vehicle is still served
        assert get_json(srv.url + "/status", TOKENS["rover01"])[0] == 200


# ---- one vehicle against another --------------------------------------------------
def _meta(bundle, path="frames/000000.jpg"):
    return tus.encode_metadata({"bundle": bundle, "path": path})


def _create(srv, length, bundle, path="frames/000000.jpg", vehicle="rover01"):
    return request(srv, "POST", "/files/", {"Upload-Length": str(length), "Upload-Metadata": _meta(bundle, path)},
                   vehicle=vehicle)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ingest")
    with IngestProcess(tmp / "data", write_tokens(tmp / "tokens.txt"), None, "--no-worker",
                       "--max-bundle-mb", "1", "--max-vehicle-mb", "1.5") as srv:
        yield srv


def _commit(srv, bundle, man: bytes, vehicle="rover01"):
    return request(srv, "POST", f"/bundles/{bundle}/commit", {"Content-Type": "application/json"},
                   json.dumps({"manifest_sha256": hashlib.sha256(man).hexdigest()}).encode(), vehicle=vehicle)


def _send(srv, bundle, path, data: bytes, vehicle="rover01"):
    resp, _ = _create(srv, len(data), bundle, path, vehicle)
    assert resp.status == 201, resp.status
    url = resp.getheader("Location")
    h = {"Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Offset": "0", "Upload-Checksum": tus.checksum_header(data)}
    assert request(srv, "PATCH", url, h, data, vehicle=vehicle)[0].status == 204
    return url


@pytest.mark.parametrize("bundle", ["20261214T060000Z_rover02", "20261214T060000Z_rover02-2", "rover02",
                                    "20261214T060000Z_rover01_rover02"])
def test_a_vehicle_cannot_use_another_vehicles_bundle_name(server, bundle):
    assert _create(server, 10, bundle)[0].status == 403
    assert request(server, "POST", f"/bundles/{bundle}/commit", {"Content-Type": "application/json"},
                   json.dumps({"manifest_sha256": "0" * 64}).encode())[0].status == 403
    assert request(server, "GET", f"/bundles/{bundle}/uploads")[0].status == 403


def test_a_manifest_naming_another_vehicle_is_refused_and_the_name_stays_free(server):
    bundle = "20261214T120000Z_rover01-3"
    data = b"frame"
    man = json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover02",
                      "files": {"frames/a.jpg": {"sha256": hashlib.sha256(data).hexdigest(), "bytes": 5}}}).encode()
    _send(server, bundle, "frames/a.jpg", data)
    _send(server, bundle, "manifest.json", man)
    resp, out = _commit(server, bundle, man)
    assert resp.status == 403 and b"rover02" in out
    assert not (server.data / "bundles" / bundle).exists()


def test_a_manifest_with_a_path_that_is_also_a_folder_is_422(server):
    bundle = "20261214T130000Z_rover01"
    sha = hashlib.sha256(b"x").hexdigest()
    man = json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover01",
                      "files": {"a": {"sha256": sha, "bytes": 1}, "a/b": {"sha256": sha, "bytes": 1}}}).encode()
    _send(server, bundle, "a", b"x")
    _send(server, bundle, "manifest.json", man)
    resp, out = _commit(server, bundle, man)
    assert resp.status == 422 and b"both as a file and as a folder" in out


@pytest.mark.parametrize("bundle,path", [("20261214T060000Z_rover01\n", "frames/a.jpg"),
                                         ("20261214T060000Z_rover01", "frames/a.jpg\n")])
def test_names_ending_in_a_newline_are_refused(server, bundle, path):
    assert _create(server, 10, bundle, path)[0].status == 400


def test_a_vehicle_cannot_reserve_the_disk_of_the_others(server):
    bundle1, bundle2 = "20261214T140000Z_rover01", "20261214T140000Z_rover01-2"
    assert _create(server, MB, bundle1, "frames/big.jpg")[0].status == 201
    resp, out = _create(server, MB, bundle2, "frames/big.jpg")        # 2 MB declared > 1.5 MB quota
    assert resp.status == 507 and b"quota" in out
    assert _create(server, MB, "20261214T140000Z_rover03", "frames/big.jpg", vehicle="rover03")[0].status == 201


def test_an_empty_patch_does_not_renew_the_expiry(server):
    resp, _ = _create(server, 100, "20261214T150000Z_rover01", "frames/e.jpg")
    url = resp.getheader("Location")
    before = request(server, "HEAD", url)[0].getheader("Upload-Expires")
    time.sleep(1.1)                       # Upload-Expires counts whole seconds
    h = {"Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Offset": "0"}
    assert request(server, "PATCH", url, h, b"")[0].status == 204
    assert request(server, "HEAD", url)[0].getheader("Upload-Expires") == before


def test_a_creation_whose_body_exceeds_its_length_leaves_nothing_behind(server):
    bundle = "20261214T160000Z_rover01"
    body = b"y" * 20
    h = {"Upload-Length": "10", "Upload-Metadata": _meta(bundle, "frames/over.jpg"),
         "Content-Type": tus.OFFSET_CONTENT_TYPE, "Upload-Checksum": tus.checksum_header(body)}
    assert request(server, "POST", "/files/", h, body)[0].status == 413
    resp, out = request(server, "GET", f"/bundles/{bundle}/uploads")
    assert resp.status == 200 and json.loads(out)["uploads"] == []


def test_status_shows_only_the_asking_vehicles_figures(server):
    bundle = "20261214T170000Z_rover02"
    data = b"frame02"
    man = json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover02",
                      "files": {"frames/a.jpg": {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}}}).encode()
    _send(server, bundle, "frames/a.jpg", data, vehicle="rover02")
    _send(server, bundle, "manifest.json", man, vehicle="rover02")
    assert _commit(server, bundle, man, vehicle="rover02")[0].status == 200
    mine = get_json(server.url + "/status", TOKENS["rover02"])[1]
    assert mine["queue"] == {"queued": 1} and mine["counters"]["bytes_received"] == len(data) + len(man)
    other = get_json(server.url + "/status", TOKENS["rover03"])[1]
    assert other["queue"] == {} and other["counters"]["bytes_received"] == 0 and other["bundles"] == []


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_a_non_finite_option_is_refused_at_start(tmp_path, value):
    r = subprocess.run([sys.executable, "-m", "tools.ingest", "--data", str(tmp_path / "d"), "--port", "0",
                        "--tokens", str(write_tokens(tmp_path / "t.txt")), "--no-worker", "--expire-hours", value],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "expire_hours" in r.stderr and "finite" in r.stderr


def test_one_worker_per_queue_a_second_waits_for_the_first(tmp_path):
    import threading
    from rover.upload.hfrqueue import IngestDB
    from rover.upload.worker import HfrWorker
    data = tmp_path / "data"
    (data / "bundles" / "20261215T000000Z_rover01").mkdir(parents=True)
    with IngestDB(data) as db:
        db.record_received("20261215T000000Z_rover01", "rover01", 1, 1, "0" * 64)
    cmd = f"{sys.executable} -c pass"
    first = HfrWorker(data, cmd, poll_s=0.05)
    assert first._take_queue_lock()            # as a worker of a killed server, still finishing
    stop = threading.Event()

    def second_worker() -> None:           # SQLite objects stay in the thread that made them
        with HfrWorker(data, cmd, poll_s=0.05) as second:
            second.stop_event = stop
            second.run()

    t = threading.Thread(target=second_worker)
    t.start()
    try:
        time.sleep(1.0)
        with IngestDB(data) as db:
            assert db.job("20261215T000000Z_rover01")["state"] == "queued"   # not taken meanwhile
        first.close()
        state = None
        for _ in range(300):
            with IngestDB(data) as db:
                state = db.job("20261215T000000Z_rover01")["state"]
            if state == "done":
                break
            time.sleep(0.1)
        assert state == "done"
    finally:
        stop.set()
        t.join(30)
