"""Dead-reckoned pose from odometry, with a fixed heading or the simulated IMU."""
from __future__ import annotations

import math

import pytest

from drivers.base import Odometry
from drivers.pose import PoseEstimator, wrap_angle
from drivers.sim.imu import SimImu
from drivers.sim.vehicle import SimVehicle
from core.config import PoseConfig, SimMotorConfig
from core.errors import ConfigError, ProtocolError


class FakeClock:
    """A manual monotonic clock, so the vehicle drives without the test waiting."""

    def __init__(self) -> None:
        self.t_ns = 1_000_000_000

    def __call__(self) -> int:
        return self.t_ns


def odo(t_ns: int, d: float) -> Odometry:
    return Odometry(t_ns=t_ns, speed_mps=0.5, distance_m=d)


def test_first_sample_is_the_origin_and_distance_goes_along_the_fixed_heading():
    est = PoseEstimator(PoseConfig(), cam_tilt_deg=30.0)
    p0 = est.update(odo(10, 5.0))       # controller odometry need not start at 0
    assert (p0.x_m, p0.y_m, p0.heading_rad, p0.cam_tilt_deg, p0.t_ns) == (0.0, 0.0, 0.0, 30.0, 10)
    p1 = est.update(odo(20, 6.5))
    assert (p1.x_m, p1.y_m) == (pytest.approx(1.5), pytest.approx(0.0))
    est2 = PoseEstimator(PoseConfig(fixed_heading_rad=math.pi / 2), 30.0)
    est2.update(odo(0, 0.0))
    p = est2.update(odo(1, 2.0))
    assert p.x_m == pytest.approx(0.0, abs=1e-12) and p.y_m == pytest.approx(2.0)
    assert p.heading_rad == pytest.approx(math.pi / 2)


def test_reversing_moves_backwards():
    est = PoseEstimator(PoseConfig(), 30.0)
    est.update(odo(0, 1.0))
    est.update(odo(1, 3.0))
    p = est.update(odo(2, 2.5))
    assert p.x_m == pytest.approx(1.5)


class ConstantTurnImu:
    """Heading rising linearly with time: the vehicle drives a circle."""

    def __init__(self, rate_rad_per_ns: float):
        self.rate = rate_rad_per_ns

    def heading_rad(self, t_ns: int) -> float:
        return wrap_angle(self.rate * t_ns)


def test_midpoint_integration_follows_a_circle_through_the_wrap():
    # radius 2 m, 1 m steps, heading sweeps past +-pi: the midpoint rule stays on the circle
    radius, n = 2.0, 40
    step_rad = 1.0 / radius
    est = PoseEstimator(PoseConfig(imu="sim"), 30.0, imu=ConstantTurnImu(step_rad))
    for k in range(n + 1):
        p = est.update(odo(k, float(k)))
    theta = n * step_rad
    # each 1 m arc is laid as a straight 1 m step along its chord: a circle scaled by arc/chord
    scale = (step_rad / 2) / math.sin(step_rad / 2)
    assert p.x_m == pytest.approx(radius * math.sin(theta) * scale, abs=1e-9)
    assert p.y_m == pytest.approx(radius * (1 - math.cos(theta)) * scale, abs=1e-9)
    assert p.heading_rad == pytest.approx(wrap_angle(theta))


def test_bad_odometry_and_missing_imu_are_clear_errors():
    est = PoseEstimator(PoseConfig(), 30.0)
    with pytest.raises(ProtocolError, match="not a finite"):
        est.update(odo(0, float("nan")))
    with pytest.raises(ConfigError, match="pose.imu"):
        PoseEstimator(PoseConfig(imu="sim"), 30.0, imu=None)

    class BrokenImu:
        def heading_rad(self, t_ns):
            return float("inf")

    with pytest.raises(ProtocolError, match="IMU heading"):
        PoseEstimator(PoseConfig(imu="sim"), 30.0, imu=BrokenImu()).update(odo(0, 0.0))


def drive(vehicle: SimVehicle, clock: FakeClock, seconds: float, dt_s: float = 0.1):
    for _ in range(int(round(seconds / dt_s))):
        clock.t_ns += int(dt_s * 1e9)
        yield vehicle.state_at()


def test_sim_imu_tracks_truth_with_drift_that_grows():
    clock = FakeClock()
    vehicle = SimVehicle(SimMotorConfig(heading_wander_deg=3.0, accel_mps2=5.0), clock=clock)
    imu = SimImu(vehicle, seed=4, bias_drift_rad_per_s=1e-3, noise_rad=2e-3)
    vehicle.command_speed(0.5)
    errs = [(s.t_ns, wrap_angle(imu.heading_rad(s.t_ns) - s.heading_rad)) for s in drive(vehicle, clock, 60.0)]
    early = [abs(e) for t, e in errs[:10]]
    late = [abs(e) for t, e in errs[-10:]]
    assert max(early) < 0.01                        # starts on the truth, noise of a few mrad
    assert 0.02 < sum(late) / len(late) < 0.12      # about 1 mrad/s for 60 s
    assert imu.heading_rad(errs[5][0]) == imu.heading_rad(errs[5][0])      # a pure function of time
    truth_span = max(abs(float(vehicle.heading_at(float(x)))) for x in range(30))
    assert truth_span > 0.01                        # the true path really turns: IMU follows it


def test_sim_imu_is_reproducible_whatever_the_query_order():
    clock = FakeClock()
    vehicle = SimVehicle(clock=clock)
    a = SimImu(vehicle, seed=9, t0_ns=0)
    b = SimImu(vehicle, seed=9, t0_ns=0)
    times = [int(x * 1e9) for x in (0.5, 300.0, 12.0, 150.5)]
    forward = [a.heading_error_rad(t) for t in times]
    backward = [b.heading_error_rad(t) for t in reversed(times)][::-1]
    assert forward == backward


def test_pose_with_sim_imu_against_vehicle_truth():
    clock = FakeClock()
    cfg = SimMotorConfig(heading_wander_deg=2.0, accel_mps2=5.0)
    vehicle = SimVehicle(cfg, clock=clock)
    imu = SimImu(vehicle, seed=1, bias_drift_rad_per_s=1e-4, noise_rad=5e-4)
    est = PoseEstimator(PoseConfig(imu="sim"), 30.0, imu=imu)
    fixed = PoseEstimator(PoseConfig(), 30.0)
    vehicle.command_speed(0.5)
    for s in drive(vehicle, clock, 60.0):
        o = odo(s.t_ns, s.distance_m)        # perfect odometry: isolate the heading's effect
        p, q = est.update(o), fixed.update(o)
    assert s.distance_m > 25
    err_imu = math.hypot(p.x_m - s.x_m, p.y_m - s.y_m)
    err_fixed = math.hypot(q.x_m - s.x_m, q.y_m - s.y_m)
    assert err_imu < 0.5 * err_fixed
    assert err_imu < 0.01 * s.distance_m


def test_sim_imu_from_config():
    vehicle = SimVehicle(clock=FakeClock())
    imu = SimImu.from_config(vehicle, PoseConfig(imu="sim", sim_imu_bias_drift_rad_per_s=0.01, sim_imu_noise_rad=0.0))
    assert imu.noise_rad == 0.0 and 0.005 <= abs(imu.bias_rate_rad_per_s) <= 0.01
    with pytest.raises(ConfigError, match=">= 0"):
        SimImu(vehicle, bias_drift_rad_per_s=-1.0)
