"""Upload benchmark: loopback tus upload vs a plain local copy of the same bundle, and resume overhead.

    .venv/bin/python -m bench.bench_upload [--frames real|large] [--mb 40] [--repeats 3] [--chunk-mb 4]

The bundle is built from the CrackForest photos in ../shared/data/cfd/images (real 480x320
JPEGs, about 32 KB each, cycled) or, with ``--frames large``, from 640x480 noise JPEGs of
about 270 KB (a stand-in for full-resolution frames). The server is ``rover-ingest`` as a
subprocess on 127.0.0.1 (no worker), the client the library's BundleUploader, no bandwidth
limit, one file at a time (and once with ``parallel=4``). Baselines in the same run: ``shutil.copytree`` of the bundle, and the same copy with an
fsync per file (the server fsyncs every acknowledged chunk).

Resume overhead: the upload is interrupted once (a) by SIGKILL of the server at half the bytes,
restarted at once, and (b) by SIGKILL of the client (``rover-upload`` subprocess) at half
the bytes, then run again; reported are the bytes sent again and the wall time beyond an
uninterrupted upload.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from core.bundle import write_manifest
from rover.upload.client import BundleUploader
from vision.camera_model import CameraModel

REPO = Path(__file__).resolve().parents[1]
CFD = REPO.parent / "shared" / "data" / "cfd" / "images"
TOKEN = "bench-token-0123456789abcdef"


def build_bundle(parent: Path, kind: str, mb: float) -> Path:
    root = parent / "20261214T060000Z_rover01"
    (root / "frames").mkdir(parents=True)
    if kind == "real":
        photos = [p.read_bytes() for p in sorted(CFD.glob("*.jpg"))]
        if not photos:
            raise SystemExit(f"no photos in {CFD}; use --frames large")
        frame = lambda i: photos[i % len(photos)]                     # noqa: E731
    else:
        rng = np.random.default_rng(0)
        tiles = [cv2.imencode(".jpg", rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
                              [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for _ in range(8)]
        frame = lambda i: tiles[i % len(tiles)]                       # noqa: E731
    rows, size, i = [], 0, 0
    while size < mb * (1 << 20):
        data = frame(i)
        (root / f"frames/{i:06d}.jpg").write_bytes(data)
        rows.append((i, 10**9 + i * 10**8, f"frames/{i:06d}.jpg"))
        size += len(data)
        i += 1
    with (root / "frames.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows([("index", "t_ns", "file"), *rows])
    with (root / "speed.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows([("t_ns", "speed_mps", "distance_m"), *((t, 0.5, 0.05 * k) for k, (_, t, _) in enumerate(rows))])
    CameraModel.default(640, 480).save(root / "camera.yaml")
    write_manifest(root, {"vehicle": "rover01"})
    return root


def bundle_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


class Server:
    def __init__(self, data: Path, tokens: Path):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.data, self.tokens, self.proc = data, tokens, None
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self) -> "Server":
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.ingest", "--data", str(self.data), "--port",
                                      str(self.port), "--tokens", str(self.tokens), "--no-worker", "--min-free-mb", "0"],
                                     cwd=REPO, stdout=subprocess.PIPE, text=True)
        if "listening" not in self.proc.stdout.readline():
            raise SystemExit("rover-ingest did not start")
        return self

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait()


def stored_bytes(data: Path) -> int:
    """Bytes the server holds (partial uploads and bundles); files may vanish while we look."""
    total = 0
    for dirpath, _, files in os.walk(data):
        for f in files:
            try:
                total += os.stat(os.path.join(dirpath, f)).st_size
            except FileNotFoundError:
                pass
    return total


def timed_copy(src: Path, dst: Path, fsync: bool) -> float:
    t0 = time.perf_counter()
    shutil.copytree(src, dst)
    if fsync:
        for p in dst.rglob("*"):
            if p.is_file():
                fd = os.open(p, os.O_RDONLY)
                os.fsync(fd)
                os.close(fd)
    return time.perf_counter() - t0


def timed_upload(bundle: Path, work: Path, chunk: int, interrupt: str | None = None,
                 cli: bool = False, parallel: int = 1, limit_bps: float | None = None) -> tuple[float, int, int, float]:
    """Seconds to delivery, bytes sent, bytes already on the server at (re)start, seconds the
    server took to restart (server interruption only)."""
    tokens = work / "tokens.txt"
    tokens.write_text(f"rover01 {TOKEN}\n")
    (bundle / "upload.json").unlink(missing_ok=True)
    srv = Server(work / "data", tokens).start()
    try:
        total = bundle_bytes(bundle)
        if interrupt == "client" or cli:
            tok = work / "token"
            tok.write_text(TOKEN)
            argv = [sys.executable, "-m", "tools.upload", str(bundle), "--to", srv.url, "--token-file", str(tok),
                    "--quiet", "--chunk-mb", str(chunk / (1 << 20))]
            t0 = time.perf_counter()
            if interrupt is None:
                out = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, check=True).stdout
                stats = dict(kv.split("=") for kv in out.split(";")[1].split() if "=" in kv)
                return time.perf_counter() - t0, int(stats["sent_bytes"]), 0, 0.0
            first = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, text=True)
            while stored_bytes(work / "data") < total / 2 and first.poll() is None:
                time.sleep(0.02)
            if first.poll() is not None:
                raise SystemExit("the client finished before it could be interrupted: use a larger --mb")
            first.send_signal(signal.SIGKILL)
            first.wait()
            out = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, check=True).stdout
            dt = time.perf_counter() - t0
            stats = dict(kv.split("=") for kv in out.split(";")[1].split() if "=" in kv)
            return dt, int(stats["sent_bytes"]), int(stats["already_on_server"]), 0.0
        up = BundleUploader(bundle, srv.url, TOKEN, chunk_bytes=chunk, backoff_base_s=0.05, backoff_max_s=0.5,
                            max_failures=30, parallel=parallel, bandwidth_bps=limit_bps)
        restart = [0.0]
        if interrupt == "server":
            def killer():
                while up.stats.bytes_sent < total / 2:
                    time.sleep(0.002)
                t = time.perf_counter()
                srv.kill()
                srv.start()
                restart[0] = time.perf_counter() - t
            th = threading.Thread(target=killer)
            th.start()
        t0 = time.perf_counter()
        up.upload()
        dt = time.perf_counter() - t0
        if interrupt == "server":
            th.join()
        return dt, up.stats.bytes_sent, up.stats.bytes_already_on_server, restart[0]
    finally:
        srv.stop()
        shutil.rmtree(work / "data", ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", choices=("real", "large"), default="real")
    ap.add_argument("--mb", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk-mb", type=float, default=4.0)
    ap.add_argument("--limit-kbps", type=float, default=0.0,
                    help="only measure how well a bandwidth limit (kilobits/s) is kept")
    args = ap.parse_args()
    chunk = int(args.chunk_mb * (1 << 20))
    with tempfile.TemporaryDirectory(prefix="bench_upload_") as tmp:
        tmp = Path(tmp)
        bundle = build_bundle(tmp / "runs", args.frames, args.mb)
        total = bundle_bytes(bundle)
        nfiles = sum(1 for p in bundle.rglob("*") if p.is_file())
        print(f"# {platform.machine()} Python {platform.python_version()}, load {os.getloadavg()[0]:.1f}; "
              f"bundle {nfiles} files, {total / 1e6:.1f} MB ({args.frames} frames), chunk {args.chunk_mb} MiB")
        if args.limit_kbps > 0:
            limit_bps = args.limit_kbps * 1000 / 8
            for parallel in (1, 4):
                dt = timed_upload(bundle, tmp, chunk, parallel=parallel, limit_bps=limit_bps)[0]
                print(f"limit {args.limit_kbps:.0f} kbit/s = {limit_bps / 1e6:.2f} MB/s, parallel={parallel}: "
                      f"{dt * 1e3:.0f} ms, {total / dt / 1e6:.2f} MB/s = {total / dt / limit_bps:.3f} x the limit")
            return
        # every scenario once per round, rounds interleaved: the machine's load hits all alike
        runs: dict[str, list] = {k: [] for k in ("copy", "copy_fsync", "upload", "upload_p4", "server_kill", "cli",
                                                 "cli_kill")}
        for r in range(args.repeats):
            runs["copy"].append(timed_copy(bundle, tmp / f"copy{r}", False))
            runs["copy_fsync"].append(timed_copy(bundle, tmp / f"copysync{r}", True))
            shutil.rmtree(tmp / f"copy{r}")
            shutil.rmtree(tmp / f"copysync{r}")
            runs["upload"].append(timed_upload(bundle, tmp, chunk))
            runs["upload_p4"].append(timed_upload(bundle, tmp, chunk, parallel=4))
            runs["server_kill"].append(timed_upload(bundle, tmp, chunk, interrupt="server"))
            runs["cli"].append(timed_upload(bundle, tmp, chunk, cli=True))
            runs["cli_kill"].append(timed_upload(bundle, tmp, chunk, interrupt="client"))
        med = {k: statistics.median(v if k.startswith("copy") else [x[0] for x in v]) for k, v in runs.items()}
        mbps = lambda s: total / s / 1e6                                     # noqa: E731
        print(f"medians of {args.repeats} interleaved rounds")
        print(f"copytree                 {med['copy'] * 1e3:8.1f} ms  {mbps(med['copy']):7.1f} MB/s")
        print(f"copytree + fsync         {med['copy_fsync'] * 1e3:8.1f} ms  {mbps(med['copy_fsync']):7.1f} MB/s")
        u = med["upload"]
        print(f"tus upload (in process)  {u * 1e3:8.1f} ms  {mbps(u):7.1f} MB/s  "
              f"= {med['copy'] / u:.3f} x copytree, {med['copy_fsync'] / u:.3f} x copy+fsync")
        p4 = med["upload_p4"]
        print(f"tus upload, parallel=4   {p4 * 1e3:8.1f} ms  {mbps(p4):7.1f} MB/s  "
              f"= {med['copy'] / p4:.3f} x copytree, {med['copy_fsync'] / p4:.3f} x copy+fsync")
        restart = statistics.median(x[3] for x in runs["server_kill"])
        resent = max(x[1] - total for x in runs["server_kill"])
        d = med["server_kill"]
        print(f"server killed at 50%     {d * 1e3:8.1f} ms  = {(d - u) * 1e3:+.0f} ms vs uninterrupted "
              f"(server restart {restart * 1e3:.0f} ms); bytes sent again, worst round: {resent} (chunk {chunk})")
        c = med["cli"]
        print(f"rover-upload CLI         {c * 1e3:8.1f} ms  {mbps(c):7.1f} MB/s  (process start included)")
        d = med["cli_kill"]
        resent = max(x[1] - (total - x[2]) for x in runs["cli_kill"])
        held = statistics.median(x[2] for x in runs["cli_kill"])
        print(f"CLI killed at 50%, rerun {d * 1e3:8.1f} ms  = {(d - c) * 1e3:+.0f} ms vs uninterrupted CLI; "
              f"rerun found {held / 1e6:.1f} MB on the server; bytes sent again, worst round: {resent}")


if __name__ == "__main__":
    main()
