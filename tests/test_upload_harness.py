"""Shared pieces of the upload / ingest tests: synthetic bundles and the real server as a subprocess.

Imported by the other tests/test_upload_*.py and tests/test_ingest_*.py modules; its own
tests check that the pieces are sound (a valid bundle, a server that starts and stops).
"""
from __future__ import annotations

import csv
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import cv2
import numpy as np

from core.bundle import write_manifest
from rover.bundle_check import check_bundle
from vision.camera_model import CameraModel

REPO = Path(__file__).resolve().parents[1]
TOKENS = {"rover01": "tok-rover01-0123456789abcdef", "rover02": "tok-rover02-0123456789abcdef",
          "rover03": "tok-rover03-0123456789abcdef"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_tokens(path: Path, hashed: tuple[str, ...] = ("rover02",)) -> Path:
    """A tokens file with one token stored as its sha256, the others in clear."""
    import hashlib
    lines = ["# vehicle tokens"]
    for v, t in TOKENS.items():
        lines.append(f"{v} sha256:{hashlib.sha256(t.encode()).hexdigest()}" if v in hashed else f"{v} {t}")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_token_file(path: Path, vehicle: str) -> Path:
    path.write_text(TOKENS[vehicle] + "\n")
    return path


def make_bundle(parent: Path, vehicle: str = "rover01", total_mb: float = 2.0, seed: int = 0,
                stamp: str = "20261214T060000Z") -> Path:
    """A closed bundle of noise JPEG frames (about ``total_mb``) with a valid manifest."""
    rng = np.random.default_rng(seed)
    root = parent / f"{stamp}_{vehicle}"
    (root / "frames").mkdir(parents=True)
    rows, size, i = [], 0, 0
    while size < total_mb * (1 << 20):
        img = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        name = f"frames/{i:06d}.jpg"
        (root / name).write_bytes(jpg.tobytes())
        rows.append((i, 1_000_000_000 + i * 100_000_000, name))
        size += len(jpg)
        i += 1
    with (root / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "t_ns", "file"])
        w.writerows(rows)
    with (root / "speed.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_ns", "speed_mps", "distance_m"])
        w.writerows((t, 0.5, 0.05 * k) for k, (_, t, _) in enumerate(rows))
    CameraModel.default(320, 240).save(root / "camera.yaml")
    write_manifest(root, {"vehicle": vehicle, "start_utc": "2026-12-14T06:00:00Z", "counts": {"frames": len(rows)}})
    return root


class IngestProcess:
    """``rover-ingest`` running as a real subprocess on 127.0.0.1."""

    def __init__(self, data: Path, tokens: Path, port: int | None = None, *extra: str):
        self.data, self.tokens = data, tokens
        self.port = port or free_port()
        self.extra = list(extra)
        self.proc: subprocess.Popen | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 90.0) -> "IngestProcess":
        argv = [sys.executable, "-m", "tools.ingest", "--data", str(self.data), "--host", "127.0.0.1",
                "--port", str(self.port), "--tokens", str(self.tokens), *self.extra]
        self.proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if "listening" not in line:
            self.proc.kill()
            raise RuntimeError(f"rover-ingest did not start: {line!r} {self.proc.stderr.read()}")
        return self

    def kill(self) -> None:
        """SIGKILL: the server dies mid-request, as in a crash or power loss of the process."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> int:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode if self.proc else 0

    def __enter__(self) -> "IngestProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def get_json(url: str, token: str | None) -> tuple[int, dict]:
    import json
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def files_under(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


# ---- tests of the harness itself -------------------------------------------------
def test_make_bundle_is_a_sound_bundle(tmp_path):
    b = make_bundle(tmp_path, total_mb=0.3)
    assert check_bundle(b) == []
    assert sum(p.stat().st_size for p in (b / "frames").iterdir()) >= 0.3 * (1 << 20)


def test_ingest_process_starts_answers_status_and_stops(tmp_path):
    tokens = write_tokens(tmp_path / "tokens.txt")
    with IngestProcess(tmp_path / "data", tokens, None, "--no-worker") as srv:
        status, body = get_json(srv.url + "/status", TOKENS["rover02"])
        assert status == 200 and body["vehicle"] == "rover02" and body["bundles"] == []
    assert srv.proc.returncode == 0
    assert (tmp_path / "data" / "partial").is_dir() and (tmp_path / "data" / "bundles").is_dir()
