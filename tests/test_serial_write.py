"""drivers.serial_write.write_all on a real pty: a write that went through whole is never a timeout,
however late its thread runs again; a port that takes nothing is one."""
import os
import threading

import pytest

import drivers.serial_write as sw
from core.errors import SerialStallError
from drivers.sim.pty import PtyPair


class _LateClock:
    """time.monotonic as a thread descheduled for a second between every two looks at the clock."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


def _slave(pty: PtyPair) -> int:
    fd = os.open(pty.device_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    return fd


def test_a_complete_write_is_not_a_timeout_on_a_late_thread(monkeypatch):
    monkeypatch.setattr(sw.time, "monotonic", _LateClock())
    with PtyPair() as pty:
        fd = _slave(pty)
        try:
            sw.write_all(fd, b"status: RUNNING\r\n", 0.05)      # pyserial's write_timeout raised here
            assert pty.read(1.0) == b"status: RUNNING\r\n"
        finally:
            os.close(fd)


def test_a_port_nobody_reads_stalls_with_what_went_out():
    with PtyPair() as pty:
        fd = _slave(pty)
        try:
            with pytest.raises(SerialStallError, match="took no byte for 0.05 s") as e:
                sw.write_all(fd, b"x" * (1 << 20), 0.05)
            assert 0 < e.value.written < 1 << 20                # the pty's buffer, no more
            assert isinstance(e.value, TimeoutError) and isinstance(e.value, OSError)
        finally:
            os.close(fd)


def test_a_slow_reader_gets_everything():
    data = bytes(range(256)) * 512                               # 128 KiB: many times a pty's buffer
    with PtyPair() as pty:
        fd = _slave(pty)
        got = bytearray()

        def read():
            while len(got) < len(data):
                got.extend(pty.read(1.0, 997))
        t = threading.Thread(target=read)
        t.start()
        try:
            sw.write_all(fd, data, 2.0)
            t.join(10)
        finally:
            os.close(fd)
    assert bytes(got) == data
