"""The motor heartbeat: polls odometry at ``motor.heartbeat_hz`` on its own thread.

Reading odometry is the heartbeat (any valid packet resets the controller's
failsafe timer), so it must not wait behind a frame capture. To keep the safety of
a single loop, the thread heartbeats only while the daemon's main loop is alive
(:meth:`tick`): if the main loop hangs, the heartbeats stop and the controller's own
failsafe stops the motors. Any error (MotorLinkLostError, ...) ends the thread and
is re-raised in the main loop by :meth:`raise_if_failed`.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from drivers.base import MotorController, Odometry
from rover.errors import StateError

log = logging.getLogger(__name__)


class MotorLoop:
    def __init__(self, motor: MotorController, heartbeat_hz: float,
                 on_odometry: Callable[[Odometry], None] | None = None, main_loop_stale_s: float = 3.0,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.motor = motor
        self.period_s = 1.0 / heartbeat_hz
        self.on_odometry = on_odometry
        self.main_loop_stale_ns = int(main_loop_stale_s * 1e9)
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: Odometry | None = None
        self._previous: Odometry | None = None
        self._alive_ns = clock()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.polls = 0
        self.first = motor.read_odometry()     # proves the link is up before READY
        self._store(self.first)
        self._thread = threading.Thread(target=self._run, name="motor-heartbeat", daemon=True)
        self._thread.start()

    def tick(self) -> None:
        """Called by the main loop every iteration: it is alive."""
        self._alive_ns = self._clock()

    @property
    def latest(self) -> Odometry:
        with self._lock:
            return self._latest

    def odometry_at(self, t_ns: int) -> Odometry:
        """Odometry at ``t_ns`` (a frame's timestamp), from the newest sample and its speed."""
        with self._lock:
            last = self._latest
        dt_s = max(-0.5, min(0.5, (t_ns - last.t_ns) * 1e-9))
        dist = max(0.0, last.distance_m + last.speed_mps * dt_s) if last.speed_mps else last.distance_m
        return Odometry(t_ns=t_ns, speed_mps=last.speed_mps, distance_m=dist, motors_enabled=last.motors_enabled)

    def _store(self, odo: Odometry) -> None:
        with self._lock:
            self._previous, self._latest = self._latest, odo

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    return
            else:
                next_t = time.monotonic()       # fell behind: do not burst to catch up
            if self._clock() - self._alive_ns > self.main_loop_stale_ns:
                self.error = StateError(f"main loop silent for over {self.main_loop_stale_ns / 1e9:g} s: "
                                        "heartbeats withheld so the controller failsafe stops the motors")
                log.error("%s", self.error)
                return
            try:
                odo = self.motor.read_odometry()
                self._store(odo)
                self.polls += 1
                if self.on_odometry is not None:
                    self.on_odometry(odo)
            except BaseException as e:          # re-raised in the main loop
                self.error = e
                log.error("motor heartbeat failed: %s: %s", type(e).__name__, e)
                return

    def raise_if_failed(self) -> None:
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> "MotorLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
