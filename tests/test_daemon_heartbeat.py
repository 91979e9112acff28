"""The motor heartbeat thread over a real pty: keeps the failsafe quiet, withholds beats when the loop hangs."""
import time

import pytest

from drivers.motor_serial import SerialMotorController
from drivers.sim.motor_controller import SimMotorControllerServer
from drivers.sim.vehicle import SimVehicle
from core.config import SimMotorConfig
from core.errors import MotorLinkLostError, StateError
from rover.motor_loop import MotorLoop


@pytest.fixture
def link():
    vehicle = SimVehicle(SimMotorConfig(accel_mps2=10.0))
    with SimMotorControllerServer(vehicle, SimMotorConfig(), failsafe_timeout_s=0.3) as server:
        with SerialMotorController(server.device_path, ack_timeout_s=0.05, retries=2) as motor:
            yield vehicle, server, motor


def test_heartbeats_keep_the_vehicle_driving_and_log_odometry(link):
    vehicle, server, motor = link
    seen = []
    with MotorLoop(motor, heartbeat_hz=20, on_odometry=seen.append, main_loop_stale_s=5.0) as loop:
        motor.set_speed(1.0)
        for _ in range(20):               # 1 s with the main loop alive
            loop.tick()
            time.sleep(0.05)
        loop.raise_if_failed()
        assert server.failsafe_trips == 0 and vehicle.state_at().speed_mps == pytest.approx(1.0)
        assert len(seen) >= 10 and seen[-1].distance_m > seen[0].distance_m
        later = loop.odometry_at(loop.latest.t_ns + 100_000_000)
        assert later.distance_m == pytest.approx(loop.latest.distance_m + 0.1 * loop.latest.speed_mps)
    motor.stop()


def test_a_silent_main_loop_lets_the_controller_failsafe_stop_the_vehicle(link):
    vehicle, server, motor = link
    with MotorLoop(motor, heartbeat_hz=20, main_loop_stale_s=0.4) as loop:
        motor.set_speed(1.0)
        deadline = time.monotonic() + 3
        while loop.error is None and time.monotonic() < deadline:
            time.sleep(0.02)             # never tick(): the main loop "hangs"
        with pytest.raises(StateError, match="main loop silent"):
            loop.raise_if_failed()
        deadline = time.monotonic() + 2
        while server.failsafe_trips == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert server.failsafe_trips == 1
    time.sleep(0.2)
    assert vehicle.state_at().speed_mps == 0.0


def test_a_severed_link_ends_the_thread_with_motor_link_lost(link):
    vehicle, server, motor = link
    with MotorLoop(motor, heartbeat_hz=20, main_loop_stale_s=5.0) as loop:
        server.sever()
        deadline = time.monotonic() + 3
        while loop.error is None and time.monotonic() < deadline:
            loop.tick()
            time.sleep(0.02)
        with pytest.raises(MotorLinkLostError):
            loop.raise_if_failed()
