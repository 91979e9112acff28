"""The operator's serial console: line commands in, short text lines out.

Commands (case and surrounding whitespace ignored): ``start``, ``stop``,
``status``, ``help``. A line ends at CR or LF (terminal programs send CR on
Enter); backspace/DEL edit the line as typed. Anything else gets an
``error: ...`` line back and never an exception: unknown commands, bytes that are
not UTF-8, control characters, lines longer than ``MAX_LINE_BYTES``. Valid
commands become events whose ``reply`` writes to this console; the daemon answers
``status`` and ``help`` (``HELP_TEXT`` is the list of commands).

``SimConsole`` is a pty pair: the daemon opens ``.device_path`` through
``ConsoleInput`` exactly like a real port; tests and tools talk on the other end
through ``.client`` (a :class:`ConsoleClient`).

Unplugging the operator's USB cable hangs up the gadget port (reads fail): the console
closes it and opens ``port`` again with back-off (0.2 s doubling to 5 s) until it is back,
however long that takes; meanwhile messages to the operator are dropped (counted) and the
run goes on (the button still works). The console is never a reason to fault.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
import unicodedata
from collections import deque

from drivers.base import OperatorEvent, OperatorInput, drain
from drivers.serial_write import write_all
from drivers.sim.pty import PtyPair
from core.errors import HardwareError, SerialLinkError, SerialStallError

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 256
EVENT_QUEUE_LEN = 32
COMMANDS = ("start", "stop", "status", "help")
HELP_TEXT = ("commands: start (begin a run), stop (end the run), status (state and counts), "
             "help (this list)")
_EDIT_KEYS = b"\x08\x7f"            # backspace, DEL
_READ_SLICE_S = 0.05
STALL_BACKOFF_S = 2.0
WRITE_TIMEOUT_S = 0.05          # no byte taken for this long: nobody reads
REOPEN_FIRST_S = 0.2
REOPEN_MAX_S = 5.0


class ConsoleInput(OperatorInput):
    def __init__(self, port: str, baud: int = 115200):
        import serial       # hardware library: imported only by the driver that needs it

        self._serial_mod = serial
        self.port = port
        self.baud = baud
        try:
            self._ser = self._open()
        except (serial.SerialException, OSError, ValueError) as e:
            raise SerialLinkError(f"console: cannot open {port} at {baud} baud: {e}") from e
        self.hangups = 0
        self.reopens = 0
        self._events: queue.Queue[OperatorEvent] = queue.Queue(maxsize=EVENT_QUEUE_LEN)
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._line = bytearray()
        self._overlong = False
        self.dropped_events = 0
        self.failed_writes = 0
        self.write_timeouts = 0
        self._stalled_until = 0.0       # monotonic time before which writes are not tried
        self.rejected_lines = 0

    def _open(self):
        # writes go through write_all with a short timeout (WRITE_TIMEOUT_S): an operator who
        # stopped reading must not stall the daemon
        return self._serial_mod.Serial(self.port, baudrate=self.baud, timeout=_READ_SLICE_S, exclusive=True)

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._read_loop, name=f"console {self.port}", daemon=True)
        self._thread.start()

    def poll(self) -> list[OperatorEvent]:
        """Events since the last call (none while hung up: the reader reopens the port)."""
        return drain(self._events)

    def notify(self, message: str) -> None:
        """One or more lines to the operator; a console nobody reads loses them (counted, logged)."""
        text = "".join(ch if ch == "\n" or not _is_control(ch) else " " for ch in str(message))
        data = "".join(line + "\r\n" for line in text.split("\n")).encode("utf-8")
        with self._write_lock:
            if self._stop.is_set():
                return
            if self._ser is None or time.monotonic() < self._stalled_until:
                self.failed_writes += 1         # hung up, or nobody reads
                return
            try:
                write_all(self._ser.fileno(), data, WRITE_TIMEOUT_S)
            except (self._serial_mod.SerialException, OSError) as e:
                if isinstance(e, SerialStallError):
                    # nobody reads: stop paying the write timeout on every message for a while
                    self.write_timeouts += 1
                    self._stalled_until = time.monotonic() + STALL_BACKOFF_S
                self.failed_writes += 1
                if self.failed_writes == 1 or self.failed_writes % 100 == 0:
                    log.warning("console on %s: %d message(s) not delivered: %s", self.port,
                                self.failed_writes, e)

    # ---- reading -----------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._ser.read(max(1, self._ser.in_waiting))
            except (self._serial_mod.SerialException, OSError, TypeError) as e:
                if self._stop.is_set():
                    return
                log.warning("console on %s: hung up (%s); reopening until it is back", self.port, e)
                self._hang_up()
                if not self._reopen():
                    return
                continue
            if data:
                self.feed(data)

    def _hang_up(self) -> None:
        self.hangups += 1
        with self._write_lock:
            ser, self._ser = self._ser, None
        self._line.clear()
        self._overlong = False
        try:
            ser.close()
        except (self._serial_mod.SerialException, OSError) as e:
            log.debug("console on %s: close after hang-up: %s", self.port, e)

    def _reopen(self) -> bool:
        """Open the port again with back-off; False when the console is being closed."""
        wait_s = REOPEN_FIRST_S
        while not self._stop.wait(wait_s):
            wait_s = min(2 * wait_s, REOPEN_MAX_S)
            try:
                ser = self._open()
            except (self._serial_mod.SerialException, OSError, ValueError):
                continue
            with self._write_lock:
                if self._stop.is_set():
                    ser.close()
                    return False
                self._ser = ser
            self.reopens += 1
            log.warning("console on %s: open again", self.port)
            return True
        return False

    def feed(self, data: bytes) -> None:
        """Process raw bytes as received from the operator (the reader thread calls this)."""
        for byte in data:
            if byte in b"\r\n":
                if self._overlong:
                    self._overlong = False
                else:
                    self._handle_line(bytes(self._line))
                self._line.clear()
            elif self._overlong:
                continue
            elif byte in _EDIT_KEYS:
                if self._line:
                    del self._line[-1]
            else:
                self._line.append(byte)
                if len(self._line) > MAX_LINE_BYTES:
                    self._reject(f"line longer than {MAX_LINE_BYTES} bytes, ignored")
                    self._overlong = True
                    self._line.clear()

    def _handle_line(self, raw: bytes) -> None:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            self._reject("input is not UTF-8 text")
            return
        if any(_is_control(ch) for ch in text):
            self._reject("control characters in input")
            return
        command = " ".join(text.split()).lower()
        if not command:
            return
        if command not in COMMANDS:
            shown = command if len(command) <= 40 else command[:40] + "..."
            self._reject(f"unknown command '{shown}' ({', '.join(COMMANDS)})")
            return
        event = OperatorEvent(action=command, source="console", t_ns=time.monotonic_ns(), reply=self.notify)
        try:
            self._events.put_nowait(event)
        except queue.Full:
            self.dropped_events += 1
            self.notify(f"error: busy, '{command}' dropped")

    def _reject(self, why: str) -> None:
        self.rejected_lines += 1
        self.notify(f"error: {why}")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with self._write_lock:
            if self._ser is None:
                return
            try:
                self._ser.close()
            except (self._serial_mod.SerialException, OSError) as e:
                log.warning("console on %s: close failed: %s", self.port, e)


def _is_control(ch: str) -> bool:
    return ch != "\t" and unicodedata.category(ch) in ("Cc", "Cf")


class ConsoleClient:
    """The operator's end of a SimConsole: send lines, read the replies."""

    def __init__(self, pty: PtyPair, max_lines: int = 1000):
        self._pty = pty
        self._lines: deque[str] = deque(maxlen=max_lines)
        self._partial = bytearray()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        # always drain, so the daemon's writes never back up into a full pty buffer
        self._thread = threading.Thread(target=self._drain, name="sim-console-operator", daemon=True)
        self._thread.start()

    def send(self, line: str) -> None:
        self.send_bytes(line.encode("utf-8") + b"\n")

    def send_bytes(self, data: bytes) -> None:
        if self._pty.write(data) != len(data):
            raise HardwareError(f"sim console {self._pty.device_path}: daemon side is not reading")

    def read_lines(self, timeout_s: float = 1.0, min_lines: int = 1) -> list[str]:
        """Lines received so far, waiting up to ``timeout_s`` for at least ``min_lines``."""
        with self._cond:
            self._cond.wait_for(lambda: len(self._lines) >= min_lines, timeout=timeout_s)
            out = list(self._lines)
            self._lines.clear()
            return out

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._pty.read(0.05)
            except HardwareError:
                return
            if not data:
                continue
            self._partial += data
            *done, rest = self._partial.split(b"\n")
            self._partial = bytearray(rest)
            with self._cond:
                for line in done:
                    self._lines.append(line.rstrip(b"\r").decode("utf-8", errors="replace"))
                self._cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class SimConsole:
    """A serial console on a pseudo-terminal: ``.device_path`` for the daemon, ``.client`` for the operator."""

    def __init__(self) -> None:
        self._pty = PtyPair()
        self.device_path: str = self._pty.device_path
        self.operator_fd: int = self._pty.master_fd
        self.client = ConsoleClient(self._pty)

    def close(self) -> None:
        self.client.close()
        self._pty.close()

    def __enter__(self) -> "SimConsole":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
