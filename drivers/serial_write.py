"""Writing to a serial port with a timeout that means "the other end takes nothing".

pyserial's own ``write_timeout`` also fires after a write that went through whole: it checks the
clock after each ``os.write``, so a thread descheduled past the timeout (a loaded Pi, a starved
CI box) reads as a stalled port, and the console then dropped the operator's next messages for
its back-off. Here the timeout runs only while the port accepts no byte, and restarts on progress.
"""
from __future__ import annotations

import os
import select
import time

from core.errors import SerialStallError


def write_all(fd: int, data: bytes, timeout_s: float) -> None:
    """All of ``data`` to the non-blocking descriptor ``fd``, or SerialStallError."""
    view = memoryview(data)
    sent = 0
    deadline = time.monotonic() + timeout_s
    while sent < len(view):
        try:
            n = os.write(fd, view[sent:])
        except (BlockingIOError, InterruptedError):
            n = 0
        if n:
            sent += n
            deadline = time.monotonic() + timeout_s          # progress: the other end reads
            continue
        left = deadline - time.monotonic()
        # readiness is read when select runs, so a late wake-up still sees a port that drained
        if left <= 0 or not select.select([], [fd], [], left)[1]:
            raise SerialStallError(f"write timeout: the port took no byte for {timeout_s:g} s", sent)
