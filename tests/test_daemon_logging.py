"""Logging goes to journald through systemd-python when it is there and we run under systemd, else stderr."""
import logging
import sys

import pytest

from rover.logsetup import setup_logging


@pytest.fixture(autouse=True)
def _restore_root():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_outside_systemd_logs_go_to_stderr(monkeypatch, capsys):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    h = setup_logging("INFO")
    assert isinstance(h, logging.StreamHandler)
    logging.getLogger("rover.test").info("hello %d", 7)
    assert "INFO rover.test: hello 7" in capsys.readouterr().err


def test_under_systemd_without_systemd_python_falls_back_to_stderr(monkeypatch, capsys):
    monkeypatch.setenv("INVOCATION_ID", "abc")
    monkeypatch.setitem(sys.modules, "systemd", None)
    monkeypatch.setitem(sys.modules, "systemd.journal", None)
    h = setup_logging("DEBUG", target="journal")
    assert type(h) is logging.StreamHandler and logging.getLogger().level == logging.DEBUG
    assert "systemd-python is not installed" in capsys.readouterr().err
    # a second call replaces our handler instead of doubling every line
    setup_logging("INFO")
    assert sum(1 for x in logging.getLogger().handlers if x is h) == 0


def test_journal_handler_is_used_when_importable(monkeypatch):
    journal = pytest.importorskip("systemd.journal")
    monkeypatch.setenv("INVOCATION_ID", "abc")
    assert isinstance(setup_logging("INFO"), journal.JournalHandler)
