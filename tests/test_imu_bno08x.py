"""The BNO08x heading driver: the Adafruit library only when built (a fake library module stands in
for it here), quaternion yaw, sign and unwrap, errors that name the part."""
import contextlib
import math
import subprocess
import sys
import time
import types

import pytest

from core.errors import HardwareError
from drivers.imu_bno08x import Bno08xImu, yaw_ccw_rad


def _quat(yaw_ccw_deg):
    h = math.radians(yaw_ccw_deg) / 2
    return (0.0, 0.0, math.sin(h), math.cos(h))       # (i, j, k, real): a turn about z


class Sensor:
    """Stands in for adafruit_bno08x's BNO08X_I2C: ``game_quaternion`` (i, j, k, real)."""

    def __init__(self, yaws, fail=False):
        self.yaws, self.reads, self.fail = list(yaws), 0, fail

    @property
    def game_quaternion(self):
        if self.fail:
            raise OSError(121, "Remote I/O error")
        y = self.yaws[min(self.reads, len(self.yaws) - 1)]
        self.reads += 1
        return (0.0, 0.0, 0.0, 0.0) if y is None else _quat(y)


class Clock:
    def __init__(self):
        self.t = 1_000_000_000

    def __call__(self):
        self.t += 20_000_000
        return self.t


def test_library_imported_only_when_built():
    code = ("import sys, drivers.factory, drivers.imu_bno08x, drivers.pose; "
            "assert 'adafruit_bno08x' not in sys.modules and 'board' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_yaw_of_a_tilted_quaternion():
    # yaw 30 deg then pitch 10 deg (ZYX): the yaw survives the tilt
    cy, sy, cp, sp = math.cos(math.radians(15)), math.sin(math.radians(15)), math.cos(math.radians(5)), math.sin(math.radians(5))
    q = (-sy * sp, cy * sp, sy * cp, cy * cp)            # q_yaw * q_pitch as (i, j, k, real)
    assert yaw_ccw_rad(*q) == pytest.approx(math.radians(30.0))


def test_heading_counter_clockwise_unwrapped_and_interpolated():
    # yaw 170 -> 180 -> -170 deg CCW: a 20 deg left turn, +20 deg, not -340
    with Bno08xImu(Sensor([170.0, 180.0, -170.0]), rate_hz=1e-3, clock=Clock()) as imu:
        imu.read()
        imu.read()
        t0, t2 = 1_020_000_000, 1_060_000_000
        assert imu.heading_rad(t0) == pytest.approx(math.radians(170.0))
        assert imu.heading_rad(t2) - imu.heading_rad(t0) == pytest.approx(math.radians(20.0))
        assert imu.heading_rad((t0 + t2) // 2) == pytest.approx(math.radians(180.0))


def test_no_report_yet_and_failures_name_the_part():
    with Bno08xImu(Sensor([None]), rate_hz=1e-3) as imu:
        with pytest.raises(HardwareError, match="BNO08x: no heading yet"):
            imu.heading_rad(2_000_000_000)
    with pytest.raises(HardwareError, match="BNO08x: read failed"):
        Bno08xImu(Sensor([0.0], fail=True))


def test_factory_builds_it_through_the_library_at_its_default_address(monkeypatch):
    """A fake adafruit_bno08x/board pair: the factory opens the part at 0x4a (the default 0x28 is the
    BNO055's) and enables the game rotation vector; without the library a clear error."""
    from drivers.factory import SimParts, pose_factory
    from core.config import RoverConfig
    opened = {}

    class FakeI2C(Sensor):
        def __init__(self, bus, address):
            super().__init__([45.0])
            opened["bus"], opened["address"] = bus, address

        def enable_feature(self, feature):
            opened["feature"] = feature

    lib = types.ModuleType("adafruit_bno08x")
    lib.BNO_REPORT_GAME_ROTATION_VECTOR = 0x08
    i2c = types.ModuleType("adafruit_bno08x.i2c")
    i2c.BNO08X_I2C = FakeI2C
    lib.i2c = i2c
    board = types.ModuleType("board")
    board.I2C = lambda: "i2c-bus"
    cfg = RoverConfig()
    cfg.pose.imu = "bno08x"
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "adafruit_bno08x", lib)
        m.setitem(sys.modules, "adafruit_bno08x.i2c", i2c)
        m.setitem(sys.modules, "board", board)
        with contextlib.ExitStack() as stack:
            make_pose = pose_factory(cfg, 30.0, stack, SimParts())
            assert opened == {"bus": "i2c-bus", "address": 0x4A, "feature": 0x08}
            assert make_pose().imu.heading_rad(time.monotonic_ns()) == pytest.approx(math.radians(45.0))
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "adafruit_bno08x", None)    # not installed
        with contextlib.ExitStack() as stack, pytest.raises(HardwareError, match="adafruit-circuitpython-bno08x"):
            pose_factory(cfg, 30.0, stack, SimParts())
