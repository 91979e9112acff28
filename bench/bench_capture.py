"""Capture-and-write benchmark of the daemon with vision off (simulated drivers, 800x600).

For each distance (default 10 m and 100 m) a fresh subprocess runs the real daemon
(`rover.daemon.Daemon` with the sim factory: SimCamera, SimMotorControllerServer on a
pty + SerialMotorController, mock button) for one run to that distance, and reports:
sustained frame rate written to the bundle against the configured rate, frame interval
jitter and capture-to-disk latency (p50/p99), sensor drops (seq gaps), CPU share and peak
RSS. The baseline, measured in the same invocation, is the simulated camera alone
(render + pacing, nothing written) at the same rate: the daemon's own cost is the
difference. Memory must not grow with distance: compare the two peak RSS figures.

    .venv/bin/python -m bench.bench_capture [--distances 10 100] [--speed 0.5] [--fps 10]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _config(distance_m: float, speed_mps: float, fps: float, out: Path):
    from core.config import load_config
    return load_config(None, {
        "vision": {"enabled": False},
        "camera": {"width": 800, "height": 600, "fps": fps},
        "operator": {"button": {"backend": "mock"}, "console": {"backend": "none"}},
        "run": {"distance_m": distance_m, "speed_mps": speed_mps, "out_dir": str(out), "min_free_mb": 50.0},
        "sim": {"motor": {"accel_mps2": 2.0}, "road": {"length_m": distance_m + 20.0}},
    })


def measure_daemon(distance_m: float, speed_mps: float, fps: float) -> dict:
    import rover.daemon as daemon_mod
    from core.bundle import BundleReader
    from rover.session import BundleWriter

    written_ns: dict[int, int] = {}

    class TimedWriter(BundleWriter):       # instrumentation only: when each frame is on disk
        def write_frame(self, frame):
            rel = super().write_frame(frame)
            written_ns[frame.t_ns] = time.monotonic_ns()
            return rel

    daemon_mod.BundleWriter = TimedWriter
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _config(distance_m, speed_mps, fps, Path(tmp))
        d = daemon_mod.Daemon(cfg, exit_after_runs=1)
        threading.Thread(target=lambda: (d.ready.wait(), d.hw.sim.button.tap(0.1)), daemon=True).start()
        rss_by_quarter: dict[int, float] = {}
        done = threading.Event()

        def sample_rss():              # RSS as the run passes 25/50/75 % of its distance
            while not done.wait(0.5):
                r = d.run_obj
                if r is not None:
                    q = int(4 * r.distance_m / distance_m)
                    if 1 <= q <= 3 and q not in rss_by_quarter:
                        rss_by_quarter[q] = round(_rss_mb(), 1)

        threading.Thread(target=sample_rss, daemon=True).start()
        cpu0, t0 = _cpu_s(), time.monotonic()
        d.run()
        wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
        done.set()
        rss_end = round(_rss_mb(), 1)
        rd = BundleReader(d.bundles[-1])
        frames = rd.frames()
        seqs = np.loadtxt(rd.path / "frames.csv", delimiter=",", skiprows=1, usecols=3, dtype=np.int64, ndmin=1)
        t = np.array([f.t_ns for f in frames], dtype=np.int64)
        lat_ms = np.array([(written_ns[x] - x) / 1e6 for x in t if x in written_ns])
    period_ms = 1000.0 / fps
    dt_ms = np.diff(t) / 1e6
    span_s = (t[-1] - t[0]) / 1e9
    return {"distance_m": distance_m, "frames": len(frames), "wall_s": round(wall, 2),
            "rate_fps": round((len(frames) - 1) / span_s, 3), "configured_fps": fps,
            "rate_ratio": round((len(frames) - 1) / span_s / fps, 4),
            "seq_gaps": int(np.sum(np.diff(seqs) - 1)),
            "interval_jitter_ms_p50": round(float(np.percentile(np.abs(dt_ms - period_ms), 50)), 3),
            "interval_jitter_ms_p99": round(float(np.percentile(np.abs(dt_ms - period_ms), 99)), 3),
            "capture_to_disk_ms_p50": round(float(np.percentile(lat_ms, 50)), 2),
            "capture_to_disk_ms_p99": round(float(np.percentile(lat_ms, 99)), 2),
            "cpu_share": round(cpu / wall, 3), "peak_rss_mb": round(_peak_rss_mb(), 1),
            "rss_mb_at_25_50_75_100pct": [rss_by_quarter.get(q) for q in (1, 2, 3)] + [rss_end]}


def measure_camera_only(seconds: float, speed_mps: float, fps: float) -> dict:
    """Baseline: the simulated camera alone at the same rate and speed, frames discarded."""
    from drivers.camera_sim import SimCamera
    from drivers.sim.vehicle import SimVehicle
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _config(seconds * speed_mps, speed_mps, fps, Path(tmp))
        vehicle = SimVehicle(cfg.sim.motor, seed=cfg.sim.road.seed)
        with SimCamera(cfg, vehicle, pace=True) as cam:
            cam.start()
            vehicle.command_speed(speed_mps)
            warm_until = time.monotonic() + 3.0       # the first road sections are generated here
            while time.monotonic() < warm_until:
                cam.capture(10.0)
            cpu0, t0 = _cpu_s(), time.monotonic()
            seqs = []
            while time.monotonic() - t0 < seconds:
                seqs.append(cam.capture(10.0).seq)
            wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
    return {"frames": len(seqs), "rate_fps": round((len(seqs) - 1) / wall, 3),
            "seq_gaps": int(np.sum(np.diff(seqs) - 1)), "cpu_share": round(cpu / wall, 3),
            "peak_rss_mb": round(_peak_rss_mb(), 1)}


def _child(args) -> None:
    if args.child == "camera":
        res = measure_camera_only(args.seconds, args.speed, args.fps)
    else:
        res = measure_daemon(float(args.child), args.speed, args.fps)
    print("RESULT " + json.dumps(res), flush=True)


def _spawn(what: str, args) -> dict:
    cmd = [sys.executable, "-m", "bench.bench_capture", "--child", what, "--speed", str(args.speed),
           "--fps", str(args.fps), "--seconds", str(args.seconds)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    for line in r.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{what}: benchmark child failed:\n{r.stderr[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--distances", type=float, nargs="+", default=[10.0, 100.0])
    ap.add_argument("--speed", type=float, default=0.5, help="driving speed, m/s (the rover's 0.5 by default)")
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=20.0, help="duration of the camera-only baseline")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args)
        return
    base = _spawn("camera", args)
    print(f"baseline (sim camera alone, {args.fps:g} fps, nothing written): {json.dumps(base)}")
    runs = [_spawn(f"{d:g}", args) for d in args.distances]
    for r in runs:
        extra = r["cpu_share"] - base["cpu_share"]
        print(f"daemon {r['distance_m']:g} m: {json.dumps(r)}  daemon cpu over baseline: {extra:+.3f}")
    if len(runs) > 1:
        print(f"peak RSS {runs[-1]['distance_m']:g} m / {runs[0]['distance_m']:g} m: "
              f"{runs[-1]['peak_rss_mb'] / runs[0]['peak_rss_mb']:.3f}")


if __name__ == "__main__":
    main()
