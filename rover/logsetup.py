"""Logging: to journald through systemd-python where it is installed, to stderr otherwise.

Under systemd (JOURNAL_STREAM or INVOCATION_ID set) the JournalHandler keeps the
log level and fields structured; stderr would also reach the journal but as flat
text. Outside systemd (a laptop, the tests) we always log to stderr so output is
visible. ``target`` forces one of them.
"""
from __future__ import annotations

import logging
import os
import sys
from typing import Literal

Target = Literal["auto", "journal", "stderr"]

_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_installed: logging.Handler | None = None


def _journal_handler() -> logging.Handler | None:
    try:
        from systemd.journal import JournalHandler  # type: ignore[import-not-found]
    except ImportError:
        return None
    return JournalHandler(SYSLOG_IDENTIFIER="rover")


def setup_logging(level: str | int = "INFO", target: Target = "auto") -> logging.Handler:
    """Install one handler on the root logger (replacing ours from an earlier call)."""
    global _installed
    handler: logging.Handler | None = None
    under_systemd = bool(os.environ.get("JOURNAL_STREAM") or os.environ.get("INVOCATION_ID"))
    if target == "journal" or (target == "auto" and under_systemd):
        handler = _journal_handler()
        if handler is None and target == "journal":
            print("rover: systemd-python is not installed; logging to stderr", file=sys.stderr)
    if handler is None:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(_FORMAT))
    root = logging.getLogger()
    if _installed is not None:
        root.removeHandler(_installed)
    root.addHandler(handler)
    root.setLevel(level if isinstance(level, int) else level.upper())
    _installed = handler
    return handler
