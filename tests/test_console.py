"""The operator console over a real pty: ConsoleInput on the slave, the operator on the master."""
from __future__ import annotations

import time

import pytest

from drivers.console import HELP_TEXT, MAX_LINE_BYTES, ConsoleInput, SimConsole
from drivers.sim.pty import PtyPair
from core.errors import SerialLinkError


@pytest.fixture
def console():
    with SimConsole() as sim:
        with ConsoleInput(sim.device_path, 115200) as con:
            con.start()
            yield sim.client, con


def wait_events(con, n: int = 1, timeout_s: float = 1.0):
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        out += con.poll()
        time.sleep(0.005)
    return out


@pytest.mark.parametrize("line,action", [("start", "start"), ("stop", "stop"), ("status", "status"),
                                         ("  STATUS \t", "status"), ("Start\r", "start")])
def test_each_command_becomes_an_event(console, line, action):
    client, con = console
    client.send(line)
    events = wait_events(con)
    assert [(e.action, e.source) for e in events] == [(action, "console")]
    assert con.poll() == []


def test_status_event_replies_to_the_operator(console):
    client, con = console
    client.send("status")
    (event,) = wait_events(con)
    event.reply("state RUNNING, frames 42")
    assert client.read_lines() == ["state RUNNING, frames 42"]


def test_help_is_an_event_the_daemon_answers(console):
    client, con = console
    client.send("help")
    (event,) = wait_events(con)
    assert event.action == "help"
    assert client.read_lines(timeout_s=0.1) == []
    event.reply(HELP_TEXT)
    assert client.read_lines() == [HELP_TEXT]


def test_notify_writes_lines_and_neutralises_control_characters(console):
    client, con = console
    con.notify("crack at 12.3 m\nwidth 2 mm\x1b[2J")
    assert client.read_lines(min_lines=2) == ["crack at 12.3 m", "width 2 mm [2J"]


def test_unknown_command_gets_an_error_line(console):
    client, con = console
    client.send("drive faster")
    assert client.read_lines() == ["error: unknown command 'drive faster' (start, stop, status, help)"]
    assert con.poll() == []


def test_non_utf8_gets_an_error_line(console):
    client, con = console
    client.send_bytes(b"st\xff\xfeart\n")
    assert client.read_lines() == ["error: input is not UTF-8 text"]
    client.send("start")            # the console still works afterwards
    assert [e.action for e in wait_events(con)] == ["start"]


def test_control_characters_get_an_error_line(console):
    client, con = console
    client.send_bytes(b"sta\x1b[Art\n")
    assert client.read_lines() == ["error: control characters in input"]
    assert con.poll() == []


def test_backspace_edits_the_line(console):
    client, con = console
    client.send_bytes(b"stax\x7frt\r")
    assert [e.action for e in wait_events(con)] == ["start"]


def test_overlong_line_is_refused_once_and_the_next_line_works(console):
    client, con = console
    client.send_bytes(b"s" * (MAX_LINE_BYTES + 500))
    assert client.read_lines() == [f"error: line longer than {MAX_LINE_BYTES} bytes, ignored"]
    client.send_bytes(b"tail of it\nstart\nstop\n")     # the first newline ends the long line
    assert [e.action for e in wait_events(con, 2)] == ["start", "stop"]
    assert client.read_lines(timeout_s=0.1) == []
    assert con.rejected_lines == 1


def test_random_garbage_never_raises(console):
    import random

    client, con = console
    rng = random.Random(5)
    for _ in range(20):
        client.send_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
    client.send_bytes(b"\nstatus\n")
    events = wait_events(con, 1)
    assert "status" in [e.action for e in events]
    assert con.rejected_lines >= 1


def test_empty_lines_are_ignored(console):
    client, con = console
    client.send_bytes(b"\r\n\n   \n")
    time.sleep(0.1)
    assert con.poll() == []
    assert client.read_lines(timeout_s=0.05) == []


def test_missing_port_is_a_clear_error():
    with pytest.raises(SerialLinkError, match="/dev/no-such-console"):
        ConsoleInput("/dev/no-such-console", 115200)


def test_notify_with_nobody_reading_does_not_block():
    from drivers.sim.pty import PtyPair

    with PtyPair() as pty, ConsoleInput(pty.device_path) as con:
        for _ in range(300):            # far beyond what a pty buffers
            con.notify("x" * 200)
        # after the first write timeout, messages are dropped at once instead of each waiting
        assert con.write_timeouts == 1
        assert con.failed_writes > 200


def test_a_hung_up_port_is_reopened_when_it_comes_back(tmp_path):
    """A real pty hung up under the console (the USB cable pulled), then a new one behind
    the same path (plugged in again): no exception at any point, and commands work again."""
    from drivers.console import ConsoleClient
    link = tmp_path / "ttyGS0"
    first = PtyPair()
    link.symlink_to(first.device_path)
    with ConsoleInput(str(link)) as con:
        con.start()
        first.close()                   # hang-up: reads on the port fail
        end = time.monotonic() + 10
        while con.hangups == 0 and time.monotonic() < end:
            assert con.poll() == []     # never raises
            time.sleep(0.01)
        assert con.hangups == 1 and not con.connected
        con.notify("nobody hears this")             # dropped, counted, no exception
        assert con.failed_writes >= 1
        with PtyPair() as second:
            tmp = tmp_path / "ttyGS0.new"
            tmp.symlink_to(second.device_path)
            tmp.replace(link)
            client = ConsoleClient(second)
            try:
                end = time.monotonic() + 20
                while not con.connected and time.monotonic() < end:
                    time.sleep(0.02)
                assert con.connected and con.reopens == 1
                client.send("status")
                end = time.monotonic() + 5
                events = []
                while not events and time.monotonic() < end:
                    events = con.poll()
                    time.sleep(0.01)
                assert [e.action for e in events] == ["status"]
                events[0].reply("state=IDLE")
                assert "state=IDLE" in client.read_lines(timeout_s=20.0)
            finally:
                client.close()


def test_second_console_on_the_same_port_is_refused(console):
    _, con = console
    with pytest.raises(SerialLinkError, match="cannot open"):
        ConsoleInput(con.port)


def test_any_bytes_never_raise_and_the_next_command_still_counts():
    from hypothesis import given, settings, strategies as st

    with SimConsole() as sim, ConsoleInput(sim.device_path) as con:
        # feed() is what the reader thread calls; driven directly, no thread races the test

        @settings(max_examples=200, deadline=None)
        @given(st.binary(max_size=600))
        def check(garbage):
            con.feed(garbage)
            con.poll()
            con.feed(b"\nstatus\n")
            events = con.poll()
            assert events and events[-1].action == "status"

        check()
        assert sim.client.read_lines(timeout_s=0.2)     # the error lines reached the operator
