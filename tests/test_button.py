"""The operator button: real gpiozero Button code on gpiozero's MockFactory pins."""
from __future__ import annotations

import os
import time

import pytest

from drivers.button import EVENT_QUEUE_LEN, ButtonInput, MockButtonInput
from core.config import ButtonConfig
from core.errors import HardwareError


@pytest.fixture
def button():
    with MockButtonInput(ButtonConfig(pin=17, hold_s=0.5, bounce_s=0.05)) as b:
        b.start()
        yield b


def actions(b) -> list[str]:
    return [e.action for e in b.poll()]


def test_short_press_is_a_toggle(button):
    button.tap(0.1)
    events = button.poll()
    assert [e.action for e in events] == ["toggle"]
    assert events[0].source == "button" and events[0].t_ns <= time.monotonic_ns()
    assert button.poll() == []
    button.tap(0.1)
    button.tap(0.1)
    assert actions(button) == ["toggle", "toggle"]


def test_nothing_happens_until_released(button):
    button.press()
    time.sleep(0.1)
    assert actions(button) == []
    button.release()
    assert actions(button) == ["toggle"]


def test_hold_is_stop_now_and_its_release_no_toggle(button):
    t0 = time.monotonic_ns()
    button.press()
    deadline = time.monotonic() + 10.0
    got = []
    while not got and time.monotonic() < deadline:
        got = button.poll()
        time.sleep(0.01)
    assert [e.action for e in got] == ["stop_now"]
    assert 0.45 <= (got[0].t_ns - t0) * 1e-9 < 3.0      # never early; late only by scheduling (a starved box)
    button.release()
    assert actions(button) == []


def test_contact_bounce_gives_one_toggle(button):
    for _ in range(5):              # a bouncing contact: 2 ms pulses before it settles
        button.press()
        time.sleep(0.002)
        button.release()
        time.sleep(0.002)
    button.press()
    time.sleep(0.12)
    button.release()
    for _ in range(3):              # and bounce on release
        time.sleep(0.002)
        button.press()
        time.sleep(0.002)
        button.release()
    assert actions(button) == ["toggle"]
    assert button.ignored_bounces == 8


def test_events_before_start_are_not_reported():
    with MockButtonInput(ButtonConfig(hold_s=0.5)) as b:
        b.tap(0.08)
        b.start()
        assert b.poll() == []
        b.tap(0.08)
        assert actions(b) == ["toggle"]


def test_event_queue_is_bounded():
    with MockButtonInput(ButtonConfig(hold_s=0.5, bounce_s=0.0)) as b:
        b.start()
        for _ in range(EVENT_QUEUE_LEN + 5):
            b.press()
            b.release()
        assert len(b.poll()) == EVENT_QUEUE_LEN
        assert b.dropped_events == 5


@pytest.mark.skipif(os.path.exists("/dev/gpiochip0") or "GPIOZERO_PIN_FACTORY" in os.environ,
                    reason="this machine has real GPIO or a chosen pin factory")
@pytest.mark.filterwarnings("ignore::gpiozero.PinFactoryFallback")
def test_real_gpio_without_hardware_is_a_clear_error():
    with pytest.raises(HardwareError, match="GPIO17"):
        ButtonInput(ButtonConfig(backend="gpio", pin=17))


def test_pin_in_use_is_a_clear_error():
    from gpiozero.pins.mock import MockFactory

    factory = MockFactory()
    first = ButtonInput(ButtonConfig(pin=5), pin_factory=factory)
    try:
        with pytest.raises(HardwareError, match="GPIO5"):
            ButtonInput(ButtonConfig(pin=5), pin_factory=factory)
    finally:
        first.close()
        factory.close()
