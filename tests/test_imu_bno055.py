"""The BNO055 heading driver (issue 12): the Adafruit library only when built; heading sign, unwrap,
interpolation, a reader thread that stops, errors that say what failed."""
import math
import subprocess
import sys
import threading
import time

import pytest

from drivers.imu_bno055 import Bno055Imu
from core.errors import HardwareError


class Sensor:
    """Stands in for adafruit_bno055.BNO055_I2C: ``euler`` is (heading, roll, pitch) in degrees,
    clockwise, 0-360, or Nones while fusion settles (the library's documented behaviour)."""

    def __init__(self, headings):
        self.headings = list(headings)
        self.reads = 0
        self.fail = False
        self.lock = threading.Lock()

    @property
    def euler(self):
        with self.lock:
            if self.fail:
                raise OSError(121, "Remote I/O error")
            h = self.headings[min(self.reads, len(self.headings) - 1)]
            self.reads += 1
            return (h, 0.0, 0.0)


class Clock:
    def __init__(self):
        self.t = 1_000_000_000

    def __call__(self):
        self.t += 20_000_000          # each read 20 ms later
        return self.t


def test_library_imported_only_when_built():
    code = ("import sys, drivers.factory, drivers.imu_bno055, drivers.pose; "
            "assert 'adafruit_bno055' not in sys.modules and 'board' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_heading_counter_clockwise_unwrapped_and_interpolated():
    # 350 -> 10 deg clockwise is a 20 deg right turn: -20 deg in the run frame, not +340
    s = Sensor([350.0, 0.0, 10.0])
    clock = Clock()
    with Bno055Imu(s, rate_hz=1e-3, clock=clock) as imu:     # thread idle: reads driven by hand
        imu.read()
        imu.read()
        t0, t2 = 1_020_000_000, 1_060_000_000
        assert imu.heading_rad(t0) == pytest.approx(math.radians(-350.0))
        assert imu.heading_rad(t2) - imu.heading_rad(t0) == pytest.approx(math.radians(-20.0))
        assert imu.heading_rad((t0 + t2) // 2) == pytest.approx(math.radians(-360.0))


def test_reader_thread_polls_and_stops():
    s = Sensor([float(k) for k in range(1000)])
    imu = Bno055Imu(s, rate_hz=200.0)
    deadline = time.monotonic() + 5
    while s.reads < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    imu.close()
    n = s.reads
    assert n >= 5 and not imu._thread.is_alive()
    time.sleep(0.05)
    assert s.reads == n


def test_failures_name_the_sensor():
    s = Sensor([None])
    s.headings = [None]
    with Bno055Imu(s, rate_hz=1e-3) as imu:
        with pytest.raises(HardwareError, match="no heading yet"):
            imu.heading_rad(time.monotonic_ns())
    s = Sensor([10.0])
    s.fail = True
    with pytest.raises(HardwareError, match="BNO055: read failed"):
        Bno055Imu(s)
    s = Sensor([10.0])
    with Bno055Imu(s, rate_hz=1e-3) as imu:
        with pytest.raises(HardwareError, match="old"):
            imu.heading_rad(time.monotonic_ns() + 5_000_000_000)


def test_factory_refuses_clearly_without_the_library():
    import contextlib
    from drivers.factory import SimParts, pose_factory
    from core.config import RoverConfig
    try:
        import adafruit_bno055  # noqa: F401
        pytest.skip("the Adafruit library is installed here")
    except ImportError:
        pass
    cfg = RoverConfig()
    cfg.pose.imu = "bno055"
    with contextlib.ExitStack() as stack, pytest.raises(HardwareError, match="adafruit-circuitpython-bno055"):
        pose_factory(cfg, 30.0, stack, SimParts())
