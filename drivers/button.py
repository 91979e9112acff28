"""The operator's start/stop button on a GPIO pin, through gpiozero.

A short press (released before ``hold_s``) is ``toggle``; holding it for ``hold_s``
is ``stop_now`` (its release then does nothing). The button is wired to ground
with the internal pull-up, so pressed = low. gpiozero filters contact bounce on
real pins (``bounce_time``); we also ignore presses shorter than ``bounce_s``,
because some pin drivers (and the mock pin) do not filter, and a bouncing contact
must never toggle a run twice.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

from drivers.base import OperatorEvent, OperatorInput, drain
from core.config import ButtonConfig
from core.errors import HardwareError
from drivers.pi_imports import explain_import_failure

log = logging.getLogger(__name__)

EVENT_QUEUE_LEN = 32


class ButtonInput(OperatorInput):
    def __init__(self, cfg: ButtonConfig, pin_factory=None):
        try:
            import gpiozero     # hardware library: imported only by the driver that needs it
        except ImportError as e:
            raise HardwareError(f"button on GPIO{cfg.pin}: {explain_import_failure('gpiozero', e)}") from e
        self.cfg = cfg
        self._events: queue.Queue[OperatorEvent] = queue.Queue(maxsize=EVENT_QUEUE_LEN)
        self._lock = threading.Lock()
        self._pressed_ns: int | None = None
        self._held = False
        self._started = False
        self.dropped_events = 0
        self.ignored_bounces = 0
        try:
            self._button = gpiozero.Button(cfg.pin, pull_up=True, hold_time=cfg.hold_s,
                                           bounce_time=cfg.bounce_s or None, pin_factory=pin_factory)
        except gpiozero.BadPinFactory as e:
            # no pin library: on a Pi 5 gpiozero needs lgpio (RPi.GPIO cannot drive its RP1)
            raise HardwareError(f"button on GPIO{cfg.pin}: {e}: "
                                + explain_import_failure("lgpio", ImportError("no module named 'lgpio'"))) from e
        except (gpiozero.GPIOZeroError, OSError) as e:     # OSError: /dev/gpiochip* permissions
            raise HardwareError(f"button on GPIO{cfg.pin}: {e}") from e

    def start(self) -> None:
        with self._lock:
            if self._started:
                return
            self._started = True
        self._button.when_pressed = self._on_pressed
        self._button.when_held = self._on_held
        self._button.when_released = self._on_released

    # gpiozero calls these from its own threads
    def _on_pressed(self) -> None:
        with self._lock:
            self._pressed_ns = time.monotonic_ns()
            self._held = False

    def _on_held(self) -> None:
        with self._lock:
            if self._pressed_ns is None or self._held:
                return
            self._held = True
        self._put("stop_now")

    def _on_released(self) -> None:
        now = time.monotonic_ns()
        with self._lock:
            pressed, held = self._pressed_ns, self._held
            self._pressed_ns, self._held = None, False
        if pressed is None or held:
            return
        if (now - pressed) * 1e-9 < self.cfg.bounce_s:
            self.ignored_bounces += 1
            return
        self._put("toggle")

    def _put(self, action: str) -> None:
        event = OperatorEvent(action=action, source="button", t_ns=time.monotonic_ns())
        try:
            self._events.put_nowait(event)
        except queue.Full:
            self.dropped_events += 1
            log.warning("button: event queue full, %s dropped", action)

    def poll(self) -> list[OperatorEvent]:
        return drain(self._events)

    def close(self) -> None:
        self._button.close()


class MockButtonInput(ButtonInput):
    """The real ButtonInput on gpiozero's MockFactory, with a finger to push it."""

    def __init__(self, cfg: ButtonConfig):
        from gpiozero.pins.mock import MockFactory

        self._factory = MockFactory()
        super().__init__(cfg, pin_factory=self._factory)
        self._pin = self._factory.pin(cfg.pin)

    def press(self) -> None:
        self._pin.drive_low()

    def release(self) -> None:
        self._pin.drive_high()

    def hold(self, seconds: float) -> None:
        """Press, keep it down for ``seconds``, release (blocks meanwhile)."""
        self.press()
        time.sleep(seconds)
        self.release()

    def tap(self, seconds: float = 0.1) -> None:
        self.hold(seconds)

    def close(self) -> None:
        super().close()
        self._factory.close()
