"""Simulated IMU heading: the vehicle's true heading seen through a drifting, noisy gyro.

A yaw gyro integrated into a heading has an error that grows with time (the
integrated bias, here a constant rate plus a slow random walk of the rate) and a
white measurement noise. The bias rate's sign and size are drawn from ``seed``,
so a run is reproducible. Readings are a pure function of ``t_ns``: asking twice
for the same time gives the same answer, and times may come in any order.
"""
from __future__ import annotations

import math
import threading

import numpy as np

from drivers.sim.vehicle import SimVehicle
from core.config import PoseConfig
from core.errors import ConfigError

_WALK_STEP_S = 1.0          # the bias rate random-walks once per simulated second


class SimImu:
    def __init__(self, vehicle: SimVehicle, seed: int = 0, bias_drift_rad_per_s: float = 2e-4,
                 noise_rad: float = 1e-3, t0_ns: int | None = None):
        if bias_drift_rad_per_s < 0 or noise_rad < 0:
            raise ConfigError("simulated IMU: bias_drift_rad_per_s and noise_rad must be >= 0")
        self.vehicle = vehicle
        self.seed = int(seed)
        self.noise_rad = float(noise_rad)
        rng = np.random.default_rng(seed)
        self.bias_rate_rad_per_s = float(rng.choice((-1.0, 1.0)) * bias_drift_rad_per_s * rng.uniform(0.5, 1.0))
        self._walk_sigma = 0.1 * bias_drift_rad_per_s
        self._walk = np.zeros(1)                # bias rate offset at each whole second
        self._rng = rng
        self._lock = threading.Lock()
        self._t0_ns = vehicle.state_at().t_ns if t0_ns is None else int(t0_ns)

    @classmethod
    def from_config(cls, vehicle: SimVehicle, cfg: PoseConfig, seed: int = 0) -> "SimImu":
        return cls(vehicle, seed=seed, bias_drift_rad_per_s=cfg.sim_imu_bias_drift_rad_per_s,
                   noise_rad=cfg.sim_imu_noise_rad)

    def heading_error_rad(self, t_ns: int) -> float:
        """Integrated gyro error at ``t_ns`` (no white noise): what a pose would drift by."""
        dt_s = max(0.0, (t_ns - self._t0_ns) * 1e-9)
        n = int(dt_s / _WALK_STEP_S)
        with self._lock:
            while n + 1 >= len(self._walk):
                # fixed-size blocks: the same seed gives the same walk whatever the query order
                extra = self._rng.normal(0.0, self._walk_sigma, size=64)
                self._walk = np.concatenate([self._walk, self._walk[-1] + np.cumsum(extra)])
            walk = self._walk
        # integral of (rate + walk) over [0, dt]: whole seconds plus the partial one
        integral = float(np.sum(walk[:n])) * _WALK_STEP_S + float(walk[n]) * (dt_s - n)
        return self.bias_rate_rad_per_s * dt_s + integral

    def heading_rad(self, t_ns: int) -> float:
        truth = self.vehicle.state_at(t_ns).heading_rad
        noise = np.random.default_rng((self.seed, int(t_ns) & 0xFFFFFFFFFFFF)).normal(0.0, self.noise_rad)
        h = truth + self.heading_error_rad(t_ns) + float(noise)
        return (h + math.pi) % (2 * math.pi) - math.pi

    def close(self) -> None:
        """Nothing to release; here so every driver closes the same way."""

    def __enter__(self) -> "SimImu":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
