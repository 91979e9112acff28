"""The backend at fleet scale: rover-hfr with engine: ray against engine: local, same run.

    .venv/bin/python -m bench.bench_fleet [--distance 30] [--ingest-bundles 8] [--ingest-distance 5]
                                          [--workers 1 2] [--work DIR] [--json FILE]

1. One rendered, stitched ``--distance`` m bundle (no detections: the shipped YOLO model runs
   afresh on the strip, in the workers): wall time of engine local, then of engine ray with each
   worker count, Ray's start-up (ray.init + the workers' actors up) measured apart. The files of
   every run are compared with local's (geojson, metrics less its wall time, mask tiles).
2. ``--ingest-bundles`` queued bundles of ``--ingest-distance`` m through a real ``rover-ingest
   --engine ray --ray-address A --concurrency 2`` process, on a cluster started with ``ray start``
   (its start-up apart): metres of road per minute, for each worker count, and for today's
   ``rover-ingest`` (engine local, one bundle at a time: "0 workers") as the baseline.
3. The per-tile step's measured share of the local run, and from it an Amdahl projection (a
   projection, not a measurement) of one bundle and of the fleet on 16 cores.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def make_run(work: Path, distance_m: float, name: str) -> Path:
    """A rendered and stitched bundle (kept in ``work`` to be reused by a later bench run)."""
    from drivers.sim.offline import render_bundle
    from core.config import load_config
    from vision.cli import stitch_bundle
    b = work / name
    if (b / "strip" / "strip.json").exists():
        return b
    shutil.rmtree(b, ignore_errors=True)
    cfg = load_config(None, {"sim": {"road": {"length_m": distance_m + 3}}})
    render_bundle(cfg, b, distance_m)
    stitch_bundle(b, progress=False)
    return b


def snapshot(b: Path) -> dict:
    out = b / "hfr"
    met = json.loads((out / "metrics.json").read_text())
    met.pop("seconds")
    return {"geo": (out / "cracks.geojson").read_bytes(), "metrics": met,
            "tiles": {p.name: p.read_bytes() for p in sorted((out / "tiles").glob("*.png"))}}


def strip_m(b: Path) -> float:
    import numpy as np
    from vision.strip_store import StripStore
    store = StripStore.open(b)
    u0, v0, u1, v1 = store.extent
    xy = store.pixel_to_run(np.array([[u0, v0], [u1, v0]], float))
    return float(xy[1, 0] - xy[0, 0])


class TimedLocal:
    """engine: local, with the per-tile step's own time summed (the part a cluster spreads)."""

    def __init__(self):
        from vision.backend.engine import LocalEngine
        self.inner = LocalEngine()
        self.tile_s = 0.0
        self.tiles = 0

    def open_seeds(self, plan, say, detector):
        return self.inner.open_seeds(plan, say, detector)

    def map(self, plan, jobs):
        step = plan.step
        for job in jobs:
            t0 = time.perf_counter()
            out = step(self.inner._source, job)
            self.tile_s += time.perf_counter() - t0
            self.tiles += 1
            yield job, out

    def close_seeds(self):
        self.inner.close_seeds()


def one_bundle(b: Path, workers: list[int]) -> dict:
    from vision.backend.pipeline import HfrOptions, run_hfr
    from vision.backend.ray_engine import RayEngine
    opts = HfrOptions(progress=False)
    quiet = lambda m: None  # noqa: E731
    timed = TimedLocal()
    t0 = time.perf_counter()
    run_hfr(b, opts, say=quiet, engine=timed)
    local_s = time.perf_counter() - t0
    want = snapshot(b)
    out = {"strip_m": round(strip_m(b), 2), "tiles": timed.tiles, "local_s": round(local_s, 2),
           "tile_step_s": round(timed.tile_s, 2), "serial_s": round(local_s - timed.tile_s, 2), "ray": {}}
    for n in workers:
        t0 = time.perf_counter()
        eng = RayEngine(workers=n)
        eng.worker_pids()                       # every worker's actor is up
        start_s = time.perf_counter() - t0
        try:
            t0 = time.perf_counter()
            run_hfr(b, opts, say=quiet, engine=eng)
            run_s = time.perf_counter() - t0
        finally:
            eng.close()
        out["ray"][n] = {"startup_s": round(start_s, 2), "run_s": round(run_s, 2),
                         "vs_local": round(run_s / local_s, 3), "identical": snapshot(b) == want}
        print(f"bench_fleet: {n} worker(s): start-up {start_s:.1f} s, run {run_s:.1f} s "
              f"({run_s / local_s:.2f}x local {local_s:.1f} s), identical {out['ray'][n]['identical']}",
              file=sys.stderr)
    # local again, last: the first run read the strip from a cold page cache and loaded the model first
    t0 = time.perf_counter()
    run_hfr(b, opts, say=quiet)
    out["local_again_s"] = round(time.perf_counter() - t0, 2)
    out["identical_again"] = snapshot(b) == want
    print(f"bench_fleet: local again {out['local_again_s']} s", file=sys.stderr)
    return out


def through_ingest(src: Path, work: Path, n_bundles: int, workers: int) -> dict:
    """``n_bundles`` copies of ``src`` queued in a fresh ingest folder, refined by rover-ingest."""
    from rover.upload.hfrqueue import IngestDB
    from vision.backend.cluster import LocalCluster
    data = work / f"ingest-{workers}"
    shutil.rmtree(data, ignore_errors=True)
    (data / "bundles").mkdir(parents=True)
    names = [f"20261215T0{i:02d}000Z_fleet{i:02d}" for i in range(n_bundles)]
    with IngestDB(data) as db:
        for name in names:
            shutil.copytree(src, data / "bundles" / name, ignore=shutil.ignore_patterns("hfr", ".hfr*"))
            db.record_received(name, "fleet", 1, 1, "0" * 64)
    (work / "tokens.txt").write_text("fleet bench-token-not-secret\n")
    metres = strip_m(src) * n_bundles
    t0 = time.perf_counter()
    # workers 0: the baseline, today's rover-ingest (engine local, one bundle at a time)
    with LocalCluster(cpus_per_node=workers) if workers else contextlib.nullcontext() as cluster:
        start_s = time.perf_counter() - t0
        argv = [sys.executable, "-m", "tools.ingest", "--data", str(data), "--host", "127.0.0.1", "--port", "0",
                "--tokens", str(work / "tokens.txt"), "--hfr-command", f"{sys.executable} -m tools.hfr --quiet"]
        if workers:
            argv += ["--engine", "ray", "--ray-address", cluster.address, "--ray-workers", str(workers),
                     "--concurrency", "2"]
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with IngestDB(data) as db:
                while True:
                    counts = db.counts()
                    if counts.get("done", 0) + counts.get("failed", 0) >= n_bundles:
                        break
                    if proc.poll() is not None:
                        raise RuntimeError(f"rover-ingest exited with {proc.returncode}")
                    time.sleep(0.5)
            wall_s = time.perf_counter() - t0
        finally:
            proc.terminate()
            proc.wait(30)
    return {"workers": workers, "bundles": n_bundles, "metres": round(metres, 2), "cluster_startup_s": round(start_s, 2),
            "wall_s": round(wall_s, 2), "m_per_min": round(metres / wall_s * 60, 2), "counts": counts}


def amdahl(local_s: float, tile_s: float, cores: int) -> float:
    """Projected wall time on ``cores`` workers: the serial rest as measured, the tiles spread."""
    return (local_s - tile_s) + tile_s / cores


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_fleet", description=__doc__.split("\n")[0])
    ap.add_argument("--distance", type=float, default=30.0, help="the single bundle's length, m")
    ap.add_argument("--ingest-bundles", type=int, default=8)
    ap.add_argument("--ingest-distance", type=float, default=5.0, help="each queued bundle's length, m")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--work", type=Path, default=ROOT / "work-tmp" / "bench_fleet", help="bundles kept here")
    ap.add_argument("--skip-single", action="store_true")
    ap.add_argument("--skip-ingest", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    import os
    # the figures only mean what they say on an idle machine: the load is recorded with them
    res: dict = {"loadavg_start": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count()}
    if not a.skip_single:
        b = make_run(a.work, a.distance, f"20261215T050000Z_sim{int(a.distance)}m")
        res["single"] = s = one_bundle(b, a.workers)
        share = s["tile_step_s"] / s["local_s"]
        t16 = amdahl(s["local_s"], s["tile_step_s"], 16)
        res["projection_16"] = {"parallel_share": round(share, 3), "bundle_s": round(t16, 2),
                                "speedup": round(s["local_s"] / t16, 2), "max_speedup": round(1 / (1 - share), 2)}
    if not a.skip_ingest:
        small = make_run(a.work, a.ingest_distance, f"20261215T040000Z_sim{int(a.ingest_distance)}m")
        res["ingest"] = []
        for n in [0, *a.workers]:
            r = through_ingest(small, a.work, a.ingest_bundles, n)
            res["ingest"].append(r)
            print(f"bench_fleet: ingest, {n} worker(s): {r['m_per_min']} m/min ({r['metres']} m in {r['wall_s']} s; "
                  f"cluster start-up {r['cluster_startup_s']} s) {r['counts']}", file=sys.stderr)
    res["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(res, indent=1)
    print(text)
    if a.json:
        a.json.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
