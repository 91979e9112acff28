"""Benchmark of the simulated camera: time per 800x600 frame on one core, and memory vs distance.

    .venv/bin/python bench/bench_render.py [--frames 60] [--distance 30]

Measured in the same run:
* baseline: the straightforward renderer (numpy ray-plane intersection per pixel + one float
  ``cv2.remap``, no anti-aliasing, blur or sensor model);
* ours: ``GroundRenderer.render`` (homography map, fixed-point maps, 3-level pyramid blend,
  motion blur) and the full ``SimCamera.capture`` (plus vibration, exposure, noise);
* section generation and window rebuild costs (amortised over the frames that use them);
* peak RSS after driving ``--distance`` m on a virtual clock against after the first 10 m;
* capture latency p50/p99/max with the background prefetch of windows and sections off and on;
* ``render_bundle`` throughput over ``--offline-m`` m (frames, JPEG writes, ground truth).
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.camera_sim import SimCamera                     # noqa: E402
from drivers.sim.offline import VirtualClock, render_bundle  # noqa: E402
from drivers.sim.render import CameraPose, GroundRenderer    # noqa: E402
from drivers.sim.road import VirtualRoad                     # noqa: E402
from drivers.sim.vehicle import SimVehicle                   # noqa: E402
from core.config import load_config                         # noqa: E402
from vision.camera_model import camera_axes_in_vehicle, rot_z  # noqa: E402


def naive_render(rays: np.ndarray, road: VirtualRoad, tex: np.ndarray, col0: int, pose: CameraPose) -> np.ndarray:
    R = rot_z(pose.heading_rad) @ camera_axes_in_vehicle(pose.pitch_deg)
    d = rays @ R.T
    s = pose.z_m / -d[..., 2]
    x = pose.x_m + s * d[..., 0]
    y = pose.y_m + s * d[..., 1]
    u = ((x - road.x_start_m) / road.r_m - 0.5 - col0).astype(np.float32)
    v = ((road.width_m / 2 - y) / road.r_m - 0.5).astype(np.float32)
    return cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def capture_latency(cfg, road_cfg, prefetch: bool, frames: int) -> np.ndarray:
    """Per-capture wall times (ms) over a drive on a virtual clock, 30 ms of other work per frame."""
    import drivers.sim.render as render_mod
    init = render_mod.GroundRenderer.__init__

    def patched(self, model, road, prefetch_=True):
        init(self, model, road, prefetch)
    render_mod.GroundRenderer.__init__ = patched
    try:
        clock = VirtualClock()
        vehicle = SimVehicle(cfg.sim.motor, clock=clock, max_length_m=cfg.sim.road.length_m)
        out = []
        with SimCamera(cfg, vehicle, clock=clock, pace=False, road=VirtualRoad(road_cfg)) as cam:
            cam.start()
            vehicle.command_speed(0.5)
            for _ in range(frames):
                clock.t_ns += int(1e9 / cfg.camera.fps)
                t = time.perf_counter()
                cam.capture(1.0)
                out.append(time.perf_counter() - t)
                time.sleep(0.03)                 # the daemon's own work between frames
        return np.array(out[10:]) * 1000
    finally:
        render_mod.GroundRenderer.__init__ = init


def ms(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1000


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--distance", type=float, default=30.0)
    ap.add_argument("--offline-m", type=float, default=5.0)
    ap.add_argument("--latency-frames", type=int, default=200)
    args = ap.parse_args()
    cv2.setNumThreads(1)                                      # "on one core"
    cfg = load_config(None, {"sim": {"road": {"length_m": args.distance + 5}}})
    road = VirtualRoad(cfg.sim.road)
    t = time.perf_counter()
    for k in range(3, 6):
        road.section(k)
    sec_ms = (time.perf_counter() - t) / 3 * 1000
    model_cam = SimCamera(cfg, SimVehicle(cfg.sim.motor), road=road)
    model = model_cam.camera_model()
    rend = GroundRenderer(model, road)
    pose = CameraPose(1.3, 0.01, 0.6, 0.004, 30.1)
    rend.render(pose, 0.5, 0.002)
    wnd = rend.current_window
    rays = model.pixel_rays()
    t_naive = ms(lambda: naive_render(rays, road, wnd.levels[0], wnd.col0, pose), args.frames)
    t_ours = ms(lambda: rend.render(pose, 0.5, 0.002), args.frames)
    t0 = time.perf_counter()
    for _ in range(5):
        rend._window = None
        rend.render(pose, 0.5, 0.002)
    t_window = (time.perf_counter() - t0) / 5 * 1000 - t_ours

    clock = VirtualClock()
    vehicle = SimVehicle(cfg.sim.motor, clock=clock, max_length_m=cfg.sim.road.length_m)
    with SimCamera(cfg, vehicle, clock=clock, pace=False, road=road) as cam:
        cam.start()
        vehicle.command_speed(0.5)
        period = int(1e9 / cfg.camera.fps)
        frames, rss10, t_cap = 0, None, 0.0
        while vehicle.state_at(clock()).distance_m < args.distance:
            clock.t_ns += period
            t1 = time.perf_counter()
            cam.capture(1.0)
            t_cap += time.perf_counter() - t1
            frames += 1
            if rss10 is None and vehicle.state_at(clock()).distance_m >= 10.0:
                rss10 = rss_mb()
        rss_end = rss_mb()
    cap_ms = t_cap / frames * 1000
    img = np.clip(rend.render(pose, 0.5, 0.002), 0, 255).astype(np.uint8)
    t_jpeg = ms(lambda: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92]), 20)

    print(f"frame {model.width}x{model.height}, road texture {cfg.sim.road.resolution_mm} mm/px, one OpenCV thread")
    print(f"baseline naive render (numpy rays + 1 float remap): {t_naive:7.2f} ms/frame")
    print(f"GroundRenderer.render (AA pyramid + blur):          {t_ours:7.2f} ms/frame  ({t_ours / t_naive:.2f} x baseline)")
    print(f"SimCamera.capture over {args.distance:.0f} m ({frames} frames, all costs): {cap_ms:7.2f} ms/frame  "
          f"({cap_ms / t_naive:.2f} x baseline, {cap_ms / (1000 / cfg.camera.fps):.2f} of the frame period)")
    print(f"road section build (1 m x 3 m at 1 mm):             {sec_ms:7.1f} ms (once per metre)")
    print(f"render window rebuild (concat + blur + pyramid):    {t_window:7.1f} ms (once per metre)")
    print(f"JPEG encode q92 (for reference):                    {t_jpeg:7.2f} ms/frame")
    print(f"peak RSS after 10 m: {rss10:.0f} MB, after {args.distance:.0f} m: {rss_end:.0f} MB")
    for prefetch in (False, True):
        lat = capture_latency(cfg, cfg.sim.road, prefetch, args.latency_frames)
        p50, p99, mx = np.percentile(lat, [50, 99, 100])
        print(f"capture latency, prefetch {'on ' if prefetch else 'off'} ({len(lat)} frames): "
              f"p50 {p50:6.1f}  p99 {p99:7.1f}  max {mx:7.1f} ms")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        b = render_bundle(cfg, Path(tmp) / "b", args.offline_m)
        dt = time.perf_counter() - t
        n = len(list((b / "frames").glob("*.jpg")))
    print(f"render_bundle {args.offline_m:.0f} m: {n} frames in {dt:.1f} s = {n / dt:.1f} frames/s "
          f"({n / dt / cfg.camera.fps:.2f} x real time, with JPEG writes and ground truth)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
