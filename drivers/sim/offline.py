"""Render a simulated drive straight into a minimal bundle, as fast as rendering allows.

No daemon, no sleeping: a virtual clock steps from frame to frame. The bundle has what
docs/bundle.md calls minimal (``frames/``, ``frames.csv``, ``speed.csv``, ``camera.yaml``)
plus the simulator's ground truth in ``sim/`` (docs/simulator.md), and with ``imu`` a ``pose.csv``
whose heading is the simulated gyro's (drivers.sim.imu: bias, bias walk, noise), as a run with
``pose.imu: sim`` writes it. ``speed.csv`` is
odometry as a controller would report it, with the configured scale bias and noise, at
about 20 Hz: it is never the truth.

    python -m drivers.sim.offline --distance 10 --out DIR [--config YAML] [--speed 0.5]
"""
from __future__ import annotations

import argparse
import datetime as dt
import csv
import dataclasses
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from drivers.camera_sim import SimCamera
from drivers.sim.vehicle import SimVehicle
from core.bundle import write_manifest
from core.config import RoverConfig, load_config
from core.clock import utc_iso, utc_now
from core.errors import BundleError, ConfigError, RoverError

ODOMETRY_HZ = 20.0
T0_NS = 10_000_000_000_000          # an arbitrary monotonic-clock origin


class VirtualClock:
    """A monotonic_ns stand-in that only moves when told to."""

    def __init__(self, t_ns: int = T0_NS):
        self.t_ns = int(t_ns)

    def __call__(self) -> int:
        return self.t_ns


class Odometer:
    """Wheel odometry of the simulated controller: scale bias, speed noise.

    Encoders count the true path with a scale error; the noise of each speed reading also
    enters the distance (a random walk), as slip and quantisation do on a real vehicle.
    """

    def __init__(self, bias: float, noise_mps: float, seed: int):
        self.bias = bias
        self.noise = noise_mps
        self._rng = np.random.default_rng([seed, 8080])
        self._walk_m = 0.0
        self._t_ns: int | None = None

    def sample(self, t_ns: int, true_speed_mps: float, true_distance_m: float) -> tuple[float, float]:
        n = float(self._rng.normal(0.0, self.noise)) if true_speed_mps != 0.0 else 0.0
        if self._t_ns is not None:
            self._walk_m += n * (t_ns - self._t_ns) * 1e-9
        self._t_ns = t_ns
        return true_speed_mps * (1.0 + self.bias) + n, true_distance_m * (1.0 + self.bias) + self._walk_m


def render_bundle(cfg: RoverConfig, out_dir: str | Path, distance_m: float, speed_mps: float = 0.5,
                  conditions=None, imu: bool = False) -> Path:
    """Drive ``distance_m`` (true path length) at ``speed_mps`` and write the bundle ``out_dir``.

    ``conditions`` (a :class:`drivers.sim.conditions.Conditions`) overrides the frame rate and
    speed and adds its stops, lighting, surface and path effects. ``imu`` adds ``pose.csv`` (dead
    reckoning on the simulated gyro's heading, at the odometry rate).
    """
    out = Path(out_dir)
    command = None
    if conditions is not None:
        from drivers.sim.conditions import stop_schedule
        cfg = conditions.apply_to(cfg)
        speed_mps = conditions.speed_mps
        command = stop_schedule(conditions, cfg.sim.motor.accel_mps2)
    if distance_m <= 0:
        raise ConfigError(f"distance {distance_m} m: must be positive")
    usable = cfg.sim.road.length_m - 1.5
    if distance_m > usable:
        raise ConfigError(f"key 'sim.road.length_m': a {distance_m} m drive needs a road of at least "
                          f"{distance_m + 1.5:.1f} m, the road is {cfg.sim.road.length_m} m")
    if out.exists() and any(out.iterdir()):
        raise BundleError(f"{out}: exists and is not empty; refusing to overwrite a bundle")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, truth_dir=out / "sim"))
    clock = VirtualClock()
    vehicle = SimVehicle(cfg.sim.motor, seed=cfg.sim.road.seed, clock=clock,
                         max_length_m=cfg.sim.road.length_m,
                         lane_change=conditions.lane_change if conditions is not None else None)
    odo = Odometer(cfg.sim.motor.odometry_scale_bias, cfg.sim.motor.odometry_noise_mps, cfg.sim.road.seed)
    pose_est = None
    if imu:
        from drivers.base import Odometry
        from drivers.pose import PoseEstimator
        from drivers.sim.imu import SimImu
        pose_est = PoseEstimator(dataclasses.replace(cfg.pose, imu="sim"), cfg.sim.camera.tilt_deg,
                                 imu=SimImu.from_config(vehicle, cfg.pose, seed=cfg.sim.road.seed))
    quality = [cv2.IMWRITE_JPEG_QUALITY, cfg.camera.jpeg_quality]
    period_ns = int(round(1e9 / cfg.camera.fps))
    odo_period_ns = int(round(1e9 / ODOMETRY_HZ))
    with SimCamera(cfg, vehicle, clock=clock, pace=False, conditions=conditions) as cam, \
            (out / "frames.csv").open("w", newline="") as ffh, (out / "speed.csv").open("w", newline="") as sfh, \
            (out / "pose.csv").open("w", newline="") if imu else open(os.devnull, "w") as pfh:
        cam.camera_model().save(out / "camera.yaml")
        fcsv, scsv, pcsv = csv.writer(ffh), csv.writer(sfh), csv.writer(pfh)
        if imu:
            pcsv.writerow(["t_ns", "x_m", "y_m", "heading_rad", "cam_tilt_deg"])
        fcsv.writerow(["index", "t_ns", "file", "seq", "exposure_us", "analogue_gain"])
        scsv.writerow(["t_ns", "speed_mps", "distance_m"])
        cam.start()
        vehicle.command_speed(speed_mps)
        t_odo = clock.t_ns
        index = 0
        while True:
            t_frame = T0_NS + index * period_ns
            while t_odo <= t_frame:                       # odometry replies up to this frame
                clock.t_ns = t_odo
                st = vehicle.state_at(t_odo)
                v, d = odo.sample(t_odo, st.speed_mps, st.distance_m)
                scsv.writerow([t_odo, f"{v:.5f}", f"{d:.5f}"])
                if pose_est is not None:
                    p = pose_est.update(Odometry(t_ns=t_odo, speed_mps=v, distance_m=d))
                    pcsv.writerow([t_odo, f"{p.x_m:.5f}", f"{p.y_m:.5f}", f"{p.heading_rad:.7f}", f"{p.cam_tilt_deg:.3f}"])
                t_odo += odo_period_ns
            clock.t_ns = t_frame
            travelled = vehicle.state_at(t_frame).distance_m
            if travelled >= distance_m:
                break
            if command is not None:
                v_cmd = command(travelled, t_frame)
                if v_cmd != speed_mps:
                    vehicle.command_speed(v_cmd)
                    speed_mps = v_cmd
            frame = cam.capture(timeout_s=cfg.camera.stall_timeout_s)
            name = f"frames/{index:06d}.jpg"
            ok, buf = cv2.imencode(".jpg", frame.image, quality)
            if not ok:
                raise BundleError(f"{out / name}: JPEG encoding failed")
            tmp = out / "frames" / f".{index:06d}.jpg.tmp"
            tmp.write_bytes(buf.tobytes())
            tmp.replace(out / name)
            fcsv.writerow([index, frame.t_ns, name, frame.seq, int(frame.exposure_us), frame.analogue_gain])
            index += 1
        ffh.flush()
        sfh.flush()
        pfh.flush()
    # closed like a daemon run, so the bundle checks sound and tools do not take it for a crash
    stop = utc_now()
    run_s = (clock.t_ns - T0_NS) / 1e9
    write_manifest(out, {"vehicle": "sim-offline", "start_utc": utc_iso(stop - dt.timedelta(seconds=run_s)),
                         "stop_utc": utc_iso(stop), "run_time_s": round(run_s, 3),
                         "stop_reason": f"rendered {distance_m:g} m", "counts": {"frames": index}})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.sim.offline",
                                 description="Render a simulated drive into a minimal bundle with ground truth")
    ap.add_argument("--distance", type=float, required=True, help="true distance to drive, m")
    ap.add_argument("--out", type=Path, required=True, help="bundle folder to create")
    ap.add_argument("--config", type=Path, default=None, help="rover YAML (default: built-in defaults)")
    ap.add_argument("--speed", type=float, default=0.5, help="driving speed, m/s")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        path = render_bundle(cfg, args.out, args.distance, args.speed)
    except RoverError as e:
        print(f"drivers.sim.offline: error: {e}", file=sys.stderr)
        return 1
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
