"""The motor controller client: docs/motor-protocol.md over pyserial.

Every command waits for the reply carrying its sequence number; a missing reply is
retransmitted (same sequence number, so a late ACK of an earlier try still counts)
up to ``retries`` times, then :class:`MotorLinkLostError`. One lock covers each
request/response so the daemon's threads can share the link. Garbage and stale
replies from the controller are skipped and counted, never raised.

A port that fails (a USB adapter unplugged or re-enumerated: read/write errors) is closed,
and the next request opens ``port`` again, so a ``/dev/serial/by-id/...`` path finds the
controller under its new ttyUSB/ttyACM name once it is back (rover.motor_loop retries with
back-off); until then every request raises :class:`MotorLinkLostError`.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque

from drivers.base import CommandRecord, MotorController, Odometry
from drivers.serial_write import write_all
from drivers.motor_protocol import (Cmd, Decoder, NackCode, Packet, Status, command_name, encode,
                                    parse_ack, parse_odometry, speed_payload)
from core.errors import HardwareError, MotorLinkLostError, ProtocolError, SerialLinkError

log = logging.getLogger(__name__)

_READ_SLICE_S = 0.005           # serial read granularity while waiting for a reply
REPLY_LEN_ACK = 9               # frame lengths, docs/motor-protocol.md
REPLY_LEN_ODOMETRY = 20


class MotorCommandRefusedError(ProtocolError):
    """The controller answered NACK (unknown command, bad payload, out of range)."""


class SerialMotorController(MotorController):
    def __init__(self, port: str, baud: int = 115200, ack_timeout_s: float = 0.1, retries: int = 3,
                 history_len: int = 1000):
        import serial       # hardware library: imported only by the driver that needs it

        self._serial_mod = serial
        self.port = port
        self.baud = int(baud)
        self.ack_timeout_s = float(ack_timeout_s)
        self.retries = int(retries)
        self._ser = None
        self.reopens = 0
        try:
            self._open()
        except (serial.SerialException, OSError, ValueError) as e:
            raise SerialLinkError(f"motor controller: cannot open {port} at {baud} baud: {e}") from e
        self._lock = threading.Lock()
        self._decoder = Decoder()
        self._seq = 0
        self._history: deque[CommandRecord] = deque(maxlen=history_len)
        self._history_lock = threading.Lock()     # readers must not wait for a slow request
        self._closed = False
        self.retransmissions = 0
        self.stale_replies = 0              # replies to an earlier sequence number (late ACKs)
        self.last_status: Status | None = None

    def _open(self) -> None:
        # exclusive: a second daemon must not interleave frames on the same controller
        self._ser = self._serial_mod.Serial(self.port, baudrate=self.baud,
                                            timeout=min(_READ_SLICE_S, self.ack_timeout_s), exclusive=True)

    def _drop_port(self) -> None:
        """The port failed: close it; the next request opens it again."""
        ser, self._ser = self._ser, None
        self._decoder = Decoder()
        try:
            ser.close()
        except (self._serial_mod.SerialException, OSError) as e:
            log.debug("motor controller on %s: close after failure: %s", self.port, e)

    # ---- MotorController interface ---------------------------------------------------
    def set_speed(self, speed_mps: float) -> None:
        payload = speed_payload(float(speed_mps))       # refuses NaN/inf before anything is sent
        self._request(Cmd.SET_SPEED, payload, "set_speed", (float(speed_mps),))

    def stop(self) -> None:
        self._request(Cmd.STOP, b"", "stop")

    def heartbeat(self) -> None:
        self._request(Cmd.HEARTBEAT, b"", "heartbeat")

    def reset_odometry(self) -> None:
        self._request(Cmd.RESET_ODOMETRY, b"", "reset")

    def read_odometry(self) -> Odometry:
        reply = self._request(Cmd.GET_ODOMETRY, b"", "odometry")
        t_ns = time.monotonic_ns()
        if reply.cmd != Cmd.ODOMETRY:
            raise ProtocolError(f"motor controller answered GET_ODOMETRY with {command_name(reply.cmd)}")
        speed, dist, flags = parse_odometry(reply.payload)
        status = Status(flags & 0x03)
        self.last_status = status
        return Odometry(t_ns=t_ns, speed_mps=speed, distance_m=dist,
                        motors_enabled=bool(status & Status.MOTORS_ENABLED))

    @property
    def failsafe_tripped(self) -> bool:
        """As of the last reply: the controller stopped the motors by itself."""
        return bool(self.last_status is not None and self.last_status & Status.FAILSAFE_TRIPPED)

    @property
    def history(self) -> list[CommandRecord]:
        with self._history_lock:
            return list(self._history)

    @property
    def decoder_stats(self) -> dict[str, int]:
        return self._decoder.stats()

    def _record(self, t_ns: int, name: str, args: tuple, acked: bool) -> None:
        with self._history_lock:
            self._history.append(CommandRecord(t_ns, name, args, acked))

    # ---- request/response ----------------------------------------------------------
    def _request(self, cmd: Cmd, payload: bytes, name: str, args: tuple = (), retries: int | None = None
                 ) -> Packet:
        retries = self.retries if retries is None else retries
        with self._lock:
            if self._closed:
                raise SerialLinkError(f"motor controller on {self.port} is closed")
            if self._ser is None:
                try:
                    self._open()
                except (self._serial_mod.SerialException, OSError, ValueError) as e:
                    raise MotorLinkLostError(f"motor controller on {self.port}: not there: {e}") from e
                self.reopens += 1
                log.warning("motor controller on %s: port open again", self.port)
            self._seq = (self._seq + 1) & 0xFF
            seq = self._seq
            frame = encode(seq, cmd, payload)
            record_t = time.monotonic_ns()
            try:
                for attempt in range(retries + 1):
                    if attempt:
                        self.retransmissions += 1
                    self._write(frame)
                    reply = self._await_reply(seq, cmd)
                    if reply is not None:
                        checked = self._check_reply(reply, cmd)     # a NACK raises here
                        self._record(record_t, name, args, True)
                        return checked
            except BaseException:
                self._record(record_t, name, args, False)
                raise
            self._record(record_t, name, args, False)
        raise MotorLinkLostError(f"motor controller on {self.port}: no reply to {cmd.name} after "
                                 f"{retries + 1} tries of {self.ack_timeout_s:.3f} s")

    def _write(self, frame: bytes) -> None:
        try:
            write_all(self._ser.fileno(), frame, max(0.5, self.ack_timeout_s))
        except (self._serial_mod.SerialException, OSError) as e:
            self._drop_port()
            raise MotorLinkLostError(f"motor controller on {self.port}: write failed: {e}") from e

    def _await_reply(self, seq: int, cmd: Cmd) -> Packet | None:
        deadline = time.monotonic() + self.ack_timeout_s
        # asking for the whole expected reply lets pyserial return in one wake-up
        expected = REPLY_LEN_ODOMETRY if cmd == Cmd.GET_ODOMETRY else REPLY_LEN_ACK
        while True:
            try:
                want = max(1, expected - self._decoder.pending, self._ser.in_waiting)
                data = self._ser.read(want)
            except (self._serial_mod.SerialException, OSError) as e:
                self._drop_port()
                raise MotorLinkLostError(f"motor controller on {self.port}: read failed: {e}") from e
            packets = self._decoder.feed(data) if data else []
            if time.monotonic() >= deadline:
                # a garbage header may be holding back a real reply: give up on it once
                packets += self._decoder.skip_partial()
            for p in packets:
                if p.seq == seq and p.cmd in (Cmd.ACK, Cmd.NACK, Cmd.ODOMETRY):
                    return p
                self.stale_replies += 1
            if time.monotonic() >= deadline:
                return None

    def _check_reply(self, reply: Packet, cmd: Cmd) -> Packet:
        if reply.cmd == Cmd.ODOMETRY:
            return reply
        acked_cmd, code = parse_ack(reply.payload)
        if acked_cmd != cmd:
            raise ProtocolError(f"motor controller acknowledged {command_name(acked_cmd)} "
                                f"for a {cmd.name} request")
        if reply.cmd == Cmd.NACK:
            try:
                reason = NackCode(code).name
            except ValueError:
                reason = f"code {code}"
            raise MotorCommandRefusedError(f"motor controller refused {cmd.name}: {reason}")
        self.last_status = Status(code & 0x03)
        return reply

    # ---- lifetime ------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
        try:
            self._request(Cmd.STOP, b"", "stop", retries=1)
        except (HardwareError, ProtocolError) as e:
            # best effort: the controller's own failsafe stops the motors anyway
            log.warning("motor controller on %s: stop at close failed: %s", self.port, e)
        with self._lock:
            self._closed = True
            if self._ser is None:
                return
            try:
                self._ser.close()
            except (self._serial_mod.SerialException, OSError) as e:
                log.warning("motor controller on %s: close failed: %s", self.port, e)
