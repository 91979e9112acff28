"""rover-ingest under load and under attack (issue 16), against the real server on 127.0.0.1.

Scenarios, each against a fresh ``rover-ingest --no-worker`` of a source tree:

- ``files``: one vehicle creates ``--files`` small uploads of one bundle (creation-with-upload,
  one keep-alive connection, as rover-upload does for small files), then commits it. Reports
  creations per second over the first 1 000 and the last 1 000 creations, the commit time,
  and another vehicle's ``/status`` latency (polled every 20 ms) while the commit runs.
- ``attack``: ``--idle`` idle connections (opened by ``--idle-procs`` client processes, so that
  no client's descriptor limit caps them) plus ``--slow`` clients sending one header line per
  second, then a valid vehicle's ``/status`` latency (20 requests, each on a new connection).

``--baseline REV`` runs the same ``files`` scenario against ``git archive REV`` (the code before
the fix) with ``--baseline-files`` files, in the same run, for the ratio.

    .venv/bin/python -m bench.bench_ingest [--files 36000] [--idle 20000 --idle-procs 2 --slow 50]
                                           [--baseline REV --baseline-files 5000]
"""
from __future__ import annotations

import argparse
import base64
import hashlib
import http.client
import json
import resource
import socket
import statistics
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOKENS = {"rover01": "tok-rover01-0123456789abcdef", "rover02": "tok-rover02-0123456789abcdef"}
TUS = "1.0.0"


def _meta(d: dict[str, str]) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in d.items())


def _checksum(b: bytes) -> str:
    return "sha256 " + base64.b64encode(hashlib.sha256(b).digest()).decode()


class Server:
    def __init__(self, tree: Path, data: Path, *extra: str):
        tokens = data.parent / "tokens.txt"
        tokens.write_text("".join(f"{v} {t}\n" for v, t in TOKENS.items()))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        argv = [sys.executable, "-m", "tools.ingest", "--data", str(data), "--host", "127.0.0.1",
                "--port", str(self.port), "--tokens", str(tokens), "--no-worker", "-v", *extra]
        self.log = data.parent / "server.log"
        self.proc = subprocess.Popen(argv, cwd=tree, stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True)
        if "listening" not in self.proc.stdout.readline():
            raise RuntimeError(f"rover-ingest in {tree} did not start")

    def close(self) -> None:
        self.proc.terminate()       # may wait for the removal of committed uploads (a thread)
        try:
            self.proc.wait(300)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _conn(port: int, timeout: float = 600.0) -> http.client.HTTPConnection:
    return http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)


def _status_latency_s(port: int, vehicle: str = "rover02") -> float:
    t0 = time.perf_counter()
    c = _conn(port, timeout=60)
    c.request("GET", "/status", headers={"Authorization": f"Bearer {TOKENS[vehicle]}"})
    r = c.getresponse()
    r.read()
    c.close()
    if r.status != 200:
        raise RuntimeError(f"/status answered {r.status}")
    return time.perf_counter() - t0


def _loop_holds(log: Path) -> str:
    """The server's own account of what held its loop (its LoopWatch warnings), worst first."""
    holds = []
    for line in log.read_text().splitlines():
        if "event loop held for" in line:
            holds.append((float(line.split("held for ")[1].split()[0]), "loop"))
        elif "garbage collection of generation" in line:
            holds.append((float(line.split(" for ")[1].split()[0]), "gc" + line.split("generation ")[1][0]))
    holds.sort(reverse=True)
    return " ".join(f"{ms:.0f}:{what}" for ms, what in holds[:6]) or "none over 20 ms"


def files_scenario(tree: Path, n_files: int, work: Path) -> dict:
    # this tree's server logs what held its loop (a baseline tree may not have the option)
    watch = ["--loop-warn-ms", "20"] if tree == REPO else []
    srv = Server(tree, work / "data", "--max-bundle-mb", "100000", "--min-free-mb", "0", *watch)
    try:
        bundle = "20261215T060000Z_rover01"
        auth = {"Authorization": f"Bearer {TOKENS['rover01']}", "Tus-Resumable": TUS}
        c = _conn(srv.port)
        table = {}
        stamps = []
        for i in range(n_files):
            rel = f"frames/{i:06d}.jpg"
            body = f"frame {i:06d} ".encode() * 16
            sha = hashlib.sha256(body).hexdigest()
            table[rel] = {"sha256": sha, "bytes": len(body)}
            c.request("POST", "/files/", body=body, headers={
                **auth, "Upload-Length": str(len(body)), "Content-Type": "application/offset+octet-stream",
                "Upload-Metadata": _meta({"bundle": bundle, "path": rel, "sha256": sha}),
                "Upload-Checksum": _checksum(body)})
            r = c.getresponse()
            r.read()
            if r.status != 201:
                raise RuntimeError(f"creation {i} answered {r.status}")
            stamps.append(time.perf_counter())
        man = json.dumps({"format": "rover-bundle", "version": 1, "vehicle": "rover01", "files": table}).encode()
        c.request("POST", "/files/", body=man, headers={
            **auth, "Upload-Length": str(len(man)), "Content-Type": "application/offset+octet-stream",
            "Upload-Metadata": _meta({"bundle": bundle, "path": "manifest.json"}), "Upload-Checksum": _checksum(man)})
        r = c.getresponse()
        r.read()
        latencies: list[float] = []
        done = threading.Event()

        started: list[float] = []

        def poll() -> None:
            while not done.is_set():
                started.append(time.perf_counter() - t0)
                latencies.append(_status_latency_s(srv.port))
                time.sleep(0.02)

        t0 = time.perf_counter()
        poller = threading.Thread(target=poll)
        poller.start()
        c.request("POST", f"/bundles/{bundle}/commit", body=json.dumps(
            {"manifest_sha256": hashlib.sha256(man).hexdigest()}).encode(),
            headers={**auth, "Content-Type": "application/json"})
        r = c.getresponse()
        r.read()
        commit_s = time.perf_counter() - t0
        done.set()
        poller.join()
        if r.status != 200:
            raise RuntimeError(f"commit answered {r.status}")
        k = min(1000, n_files - 1)
        time.sleep(0.2)
        phases = [ln.split("files; ", 1)[1].strip() for ln in srv.log.read_text().splitlines()
                  if "commit " in ln and ("files; plan" in ln or "files; verify" in ln)]
        t_stop = time.perf_counter()
        srv.close()                      # SIGTERM right after the commit: the removals still queued
        stop_s = time.perf_counter() - t_stop
        return {"files": n_files, "stop_after_commit_s": stop_s,
                "creations_per_s_first_1000": k / (stamps[k] - stamps[0]),
                "creations_per_s_last_1000": k / (stamps[-1] - stamps[-1 - k]),
                "commit_s": commit_s,
                "status_during_commit_max_ms": 1000 * max(latencies),
                "status_during_commit_median_ms": 1000 * statistics.median(latencies),
                # when the slowest poll started, from the commit's start: which phase held the loop
                "status_max_at_s": started[latencies.index(max(latencies))],
                "status_polls": len(latencies), "server_phases": phases[-1] if phases else "n/a",
                "loop_held_ms": _loop_holds(srv.log)}
    finally:
        srv.close()


def hold_idle(port: int, n: int) -> None:
    """A client process: ``n`` idle connections to 127.0.0.1:port, held until stdin closes."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", port))
        socks.append(s)
    print(f"holding {len(socks)}", flush=True)
    sys.stdin.read()
    for s in socks:
        s.close()


def attack_scenario(tree: Path, n_idle: int, n_slow: int, work: Path, procs: int = 2) -> dict:
    srv = Server(tree, work / "data_attack")
    holders: list[subprocess.Popen] = []
    slow: list[socket.socket] = []
    stop = threading.Event()
    try:
        # each client process stays below its own descriptor limit (20 000 here)
        for k in range(procs):
            share = n_idle // procs + (k < n_idle % procs)
            holders.append(subprocess.Popen([sys.executable, "-m", "bench.bench_ingest", "--hold-idle",
                                             str(srv.port), str(share)], cwd=REPO, stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, text=True))
        held = 0
        for h in holders:
            line = h.stdout.readline()
            if not line.startswith("holding"):
                raise RuntimeError(f"an idle-connection client failed: {line!r}")
            held += int(line.split()[1])
        for _ in range(n_slow):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(b"GET /status HTTP/1.1\r\nHost: x\r\n")
            slow.append(s)

        def drip() -> None:
            i = 0
            while not stop.wait(1.0):
                for s in slow:
                    try:
                        s.sendall(f"X-Drip-{i}: 1\r\n".encode())
                    except OSError:
                        pass
                i += 1

        dripper = threading.Thread(target=drip)
        dripper.start()
        time.sleep(2.0)
        lat = []
        for _ in range(20):
            try:
                lat.append(_status_latency_s(srv.port, "rover01"))
            except (OSError, RuntimeError):
                lat.append(float("inf"))
        time.sleep(12.0)           # past the 10 s header deadline: are the slow clients gone?
        slow_open = 0
        for s in slow:
            try:
                s.sendall(b"X-Late: 1\r\n")
                s.settimeout(0.01)
                slow_open += s.recv(1) != b""
            except (socket.timeout, BlockingIOError):
                slow_open += 1
            except OSError:
                pass
        return {"idle": held, "idle_procs": procs, "slow": n_slow, "valid_status_max_ms": 1000 * max(lat),
                "valid_status_median_ms": 1000 * statistics.median(lat),
                "slow_clients_open_after_12_s": slow_open}
    finally:
        stop.set()
        for s in slow:
            s.close()
        for h in holders:
            h.stdin.close()
            h.wait(60)
        srv.close()


def _export(rev: str, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    tar = dest / "tree.tar"
    subprocess.run(["git", "archive", "-o", str(tar), rev], cwd=REPO, check=True)
    with tarfile.open(tar) as t:
        t.extractall(dest / "tree", filter="data")
    return dest / "tree"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--files", type=int, default=36000, help="0: no files scenario")
    ap.add_argument("--idle", type=int, default=20000)
    ap.add_argument("--idle-procs", type=int, default=2, help="client processes opening the idle connections")
    ap.add_argument("--hold-idle", nargs=2, type=int, metavar=("PORT", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--slow", type=int, default=50)
    ap.add_argument("--baseline", help="git revision to compare with (the code before the fix)")
    ap.add_argument("--baseline-files", type=int, default=5000)
    ap.add_argument("--skip-attack", action="store_true")
    ap.add_argument("--keep", type=Path, help="keep the servers' data and logs in this folder (server.log)")
    a = ap.parse_args(argv)
    if a.hold_idle:
        hold_idle(*a.hold_idle)
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_ingest_") as tmp:
        tmp = Path(tmp)
        if a.keep:
            a.keep.mkdir(parents=True, exist_ok=False)
            tmp = a.keep
        results = _Printer()
        if a.baseline:
            base = _export(a.baseline, tmp / "base")
            (tmp / "b").mkdir()
            results["baseline"] = files_scenario(base, a.baseline_files, tmp / "b")
            (tmp / "n").mkdir()
            results["now_same_files"] = files_scenario(REPO, a.baseline_files, tmp / "n")
        if a.files and not (a.baseline and a.files == a.baseline_files):     # not the same run twice
            (tmp / "f").mkdir()
            results["now"] = files_scenario(REPO, a.files, tmp / "f")
        if not a.skip_attack:
            (tmp / "a").mkdir()
            results["attack"] = attack_scenario(REPO, a.idle, a.slow, tmp / "a", a.idle_procs)
    return 0


class _Printer(dict):
    """Prints each scenario's figures as soon as they are in (a later failure loses nothing)."""

    def __setitem__(self, name: str, r: dict) -> None:
        super().__setitem__(name, r)
        print(name + ": " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()),
              flush=True)


if __name__ == "__main__":
    sys.exit(main())
