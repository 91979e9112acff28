"""Shared by the daemon tests: small fast configs, a daemon on a thread, a notify socket."""
from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

from core.config import load_config
from rover.daemon import Daemon
from rover.notify import SdNotifier


def fast_config(tmp_path: Path, **sections):
    """Sim everything, vision off, small frames, a quick vehicle: runs take seconds."""
    base = {
        "camera": {"width": 160, "height": 120, "fps": 10.0, "stall_timeout_s": 2.0},
        # failsafe and main-loop watch far above the stalls of a starved CI machine (seen: 5 s);
        # the tests of the failsafe itself set their own
        "motor": {"failsafe_timeout_s": 2.0, "reconnect_s": 1.0, "main_loop_stale_s": 30.0},
        "operator": {"button": {"backend": "mock", "hold_s": 1.5}, "console": {"backend": "sim"}},
        "run": {"speed_mps": 2.0, "distance_m": 0.0, "out_dir": str(tmp_path / "runs"), "min_free_mb": 1.0},
        "vision": {"enabled": False},
        "sim": {"motor": {"accel_mps2": 8.0}, "road": {"length_m": 40.0, "resolution_mm": 2.0}},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return load_config(None, base)


class NotifySocket:
    """The service manager's end: a datagram socket the daemon's SdNotifier sends to."""

    def __init__(self, tmp_path: Path):
        self.path = str(tmp_path / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[dict] = []
        self._stop = threading.Event()
        # like systemd, read continuously (the kernel queue holds only ~10 datagrams)
        self._thread = threading.Thread(target=self._receive, name="notify-socket", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.sock.recv(65536).decode()
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                return
            self.messages.append(dict(line.split("=", 1) for line in raw.split("\n") if "=" in line))

    def drain(self) -> list[dict]:
        time.sleep(0.1)
        return list(self.messages)

    def notifier(self, watchdog_s: float | None = None) -> SdNotifier:
        return SdNotifier(self.path, watchdog_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()


class DaemonThread:
    """Runs Daemon.run() on a thread; keeps its exception for the test to inspect."""

    def __init__(self, cfg, notifier=None, exit_after_runs=None):
        self.daemon = Daemon(cfg, notifier, exit_after_runs=exit_after_runs)
        self.error: BaseException | None = None
        self.rc: int | None = None
        self.thread = threading.Thread(target=self._run, name="daemon-under-test", daemon=True)

    def _run(self) -> None:
        try:
            self.rc = self.daemon.run()
        except BaseException as e:
            self.error = e

    def __enter__(self) -> "DaemonThread":
        self.thread.start()
        deadline = time.monotonic() + 120
        while not self.daemon.ready.wait(0.05):
            if not self.thread.is_alive() or time.monotonic() > deadline:
                self.__exit__()          # no daemon thread outlives its test
                raise AssertionError(f"daemon did not become ready: {self.error!r}")
        return self

    def __exit__(self, *exc) -> None:
        self.daemon.request_shutdown("test over")
        self.thread.join(timeout=60)
        assert not self.thread.is_alive(), "daemon did not shut down"

    @property
    def hw(self):
        return self.daemon.hw

    def wait_for(self, predicate, timeout_s: float = 60.0, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; state {self.daemon.state}, error {self.error!r}")
            if not self.thread.is_alive() and not predicate():
                raise AssertionError(f"daemon ended while waiting for {what}: {self.error!r}")
            time.sleep(0.02)

    def join(self, timeout_s: float = 60.0) -> None:
        self.thread.join(timeout=timeout_s)
        assert not self.thread.is_alive(), "daemon still running"
