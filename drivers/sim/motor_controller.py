"""Simulated motor controller: serves docs/motor-protocol.md on a pseudo-terminal.

It drives a :class:`SimVehicle` and behaves like a RoboClaw-class controller:
every valid request is answered (ACK, NACK or ODOMETRY) with the request's
sequence number, odometry carries a scale bias and noise (it is never truth), and
when no valid packet arrives within ``failsafe_timeout_s`` it stops the vehicle by
itself and latches FAILSAFE_TRIPPED until the next SET_SPEED. Tests script it:
``sever()``/``restore()`` cut and reconnect the wire, ``inject_garbage()`` sends
junk to the client, ``history`` lists what it received.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.motor_protocol import (Cmd, Decoder, NackCode, Packet, Status, ack_payload, command_name,
                                    encode, nack_payload, odometry_payload, parse_speed)
from drivers.sim.pty import PtyPair
from drivers.sim.vehicle import SimVehicle
from core.config import SimMotorConfig
from core.errors import HardwareError, ProtocolError

log = logging.getLogger(__name__)

MAX_SPEED_MPS = 3.0             # the controller refuses faster commands (NACK OUT_OF_RANGE)
ENCODER_STEP_M = 0.0005         # odometry distance is quantised to encoder ticks
_POLL_S = 0.002                 # failsafe resolution


@dataclass(frozen=True)
class ReceivedCommand:
    t_ns: int
    seq: int
    command: str                # Cmd name, or the hex id of an unknown command
    args: tuple = ()


class SimMotorControllerServer:
    def __init__(self, vehicle: SimVehicle, cfg: SimMotorConfig | None = None,
                 failsafe_timeout_s: float = 0.3, seed: int = 0, history_len: int = 10000):
        self.vehicle = vehicle
        self.cfg = cfg or SimMotorConfig()
        self.failsafe_timeout_s = float(failsafe_timeout_s)
        self._rng = np.random.default_rng(seed)
        self._pty = PtyPair()
        self.device_path: str = self._pty.device_path
        self._decoder = Decoder()
        self._lock = threading.Lock()
        self._history: deque[ReceivedCommand] = deque(maxlen=history_len)
        self._severed = threading.Event()
        self._stop = threading.Event()
        self._last_valid_ns: int | None = None      # failsafe is armed by the first valid packet
        self._motors_enabled = True
        self._failsafe_latched = False
        self.failsafe_trips = 0
        self.failsafe_trip_t_ns: list[int] = []
        self._odo_zero_m = 0.0                      # true distance at the last RESET_ODOMETRY
        self._thread = threading.Thread(target=self._serve, name="sim-motor-controller", daemon=True)
        self._thread.start()

    # ---- scripting for tests ----------------------------------------------------
    def sever(self) -> None:
        """Cut the wire: bytes from the client are lost and nothing is answered."""
        self._severed.set()

    def restore(self) -> None:
        self._severed.clear()

    def inject_garbage(self, data: bytes) -> None:
        """Send junk to the client, as electrical noise on the TX line would."""
        self._pty.write(bytes(data))

    @property
    def history(self) -> list[ReceivedCommand]:
        with self._lock:
            return list(self._history)

    @property
    def decoder_stats(self) -> dict[str, int]:
        with self._lock:
            return self._decoder.stats()

    @property
    def status(self) -> Status:
        with self._lock:
            return self._status()

    def _status(self) -> Status:
        s = Status(0)
        if self._motors_enabled:
            s |= Status.MOTORS_ENABLED
        if self._failsafe_latched:
            s |= Status.FAILSAFE_TRIPPED
        return s

    # ---- the controller loop ----------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._pty.read(_POLL_S)
            except HardwareError:
                if self._stop.is_set():
                    return
                log.exception("simulated motor controller: pty failed")
                self.vehicle.stop()         # a dead controller must not leave the vehicle driving
                return
            if data and not self._severed.is_set():
                with self._lock:
                    packets = self._decoder.feed(data)
                for p in packets:
                    self._handle(p)
            self._check_failsafe()

    def _check_failsafe(self) -> None:
        with self._lock:
            if self._last_valid_ns is None or not self._motors_enabled:
                return
            now = time.monotonic_ns()
            if now - self._last_valid_ns <= self.failsafe_timeout_s * 1e9:
                return
            self._motors_enabled = False
            self._failsafe_latched = True
            self.failsafe_trips += 1
            self.failsafe_trip_t_ns.append(now)
        self.vehicle.stop()
        log.warning("simulated motor controller: no valid packet for %.3f s, failsafe stop",
                    self.failsafe_timeout_s)

    def _handle(self, p: Packet) -> None:
        now = time.monotonic_ns()
        args: tuple = ()
        reply_cmd, reply = Cmd.ACK, b""
        with self._lock:
            self._last_valid_ns = now
            try:
                if p.cmd == Cmd.SET_SPEED:
                    speed = parse_speed(p.payload)
                    args = (speed,)
                    if not math.isfinite(speed) or abs(speed) > MAX_SPEED_MPS:
                        reply_cmd, reply = Cmd.NACK, nack_payload(p.cmd, NackCode.OUT_OF_RANGE)
                    else:
                        self._motors_enabled = True
                        self._failsafe_latched = False
                        self.vehicle.command_speed(speed)
                elif p.cmd in (Cmd.STOP, Cmd.GET_ODOMETRY, Cmd.HEARTBEAT, Cmd.RESET_ODOMETRY):
                    if p.payload:
                        raise ProtocolError(f"{command_name(p.cmd)} takes no payload")
                    if p.cmd == Cmd.STOP:
                        self.vehicle.stop()
                    elif p.cmd == Cmd.GET_ODOMETRY:
                        reply_cmd, reply = Cmd.ODOMETRY, self._odometry()
                    elif p.cmd == Cmd.RESET_ODOMETRY:
                        self._odo_zero_m = self.vehicle.state_at().distance_m
                else:
                    reply_cmd, reply = Cmd.NACK, nack_payload(p.cmd, NackCode.UNKNOWN_COMMAND)
            except ProtocolError:
                reply_cmd, reply = Cmd.NACK, nack_payload(p.cmd, NackCode.BAD_PAYLOAD)
            if reply_cmd == Cmd.ACK:
                reply = ack_payload(p.cmd, self._status())
            self._history.append(ReceivedCommand(now, p.seq, command_name(p.cmd), args))
        self._pty.write(encode(p.seq, reply_cmd, reply))

    def _odometry(self) -> bytes:
        truth = self.vehicle.state_at()
        scale = 1.0 + self.cfg.odometry_scale_bias
        speed = truth.speed_mps * scale
        if truth.speed_mps != 0.0:
            speed += float(self._rng.normal(0.0, self.cfg.odometry_noise_mps))
        dist = (truth.distance_m - self._odo_zero_m) * scale
        dist = round(dist / ENCODER_STEP_M) * ENCODER_STEP_M
        return odometry_payload(speed, dist, self._status())

    # ---- lifetime ------------------------------------------------------------------
    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle.stop()
        self._pty.close()

    def __enter__(self) -> "SimMotorControllerServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
