"""The service watchdog (issue 15, item 7): WATCHDOG=1 every loop iteration, and a
camera.stall_timeout_s that could outlast WatchdogSec refused before READY."""
import time

import pytest

from daemon_support import DaemonThread, NotifySocket, fast_config
from rover.daemon import Daemon
from core.errors import ConfigError
from rover.notify import check_watchdog_margin


def test_main_loop_pings_the_watchdog_every_iteration(tmp_path):
    cfg = fast_config(tmp_path, camera={"fps": 20.0})
    ns = NotifySocket(tmp_path)
    # WatchdogSec=10: a ping rate-limited to half of it would come once or twice in these 40
    # frames; a starved reader may lose a few datagrams (the kernel queues ~10), never most
    with DaemonThread(cfg, ns.notifier(watchdog_s=10.0)) as dt:
        t0 = time.monotonic()
        dt.wait_for(lambda: dt.daemon.frames_seen >= 40, what="40 frames")
        elapsed_s = time.monotonic() - t0
    pings = [m for m in ns.drain() if m.get("WATCHDOG") == "1"]
    ns.close()
    assert len(pings) >= max(10, elapsed_s / 5.0 + 5)


def test_stall_timeout_longer_than_the_watchdog_is_refused_before_ready(tmp_path):
    cfg = fast_config(tmp_path, camera={"stall_timeout_s": 5.0})
    ns = NotifySocket(tmp_path)
    d = Daemon(cfg, ns.notifier(watchdog_s=5.0))
    with pytest.raises(ConfigError, match=r"camera\.stall_timeout_s.*WATCHDOG_USEC"):
        d.run()
    msgs = ns.drain()
    ns.close()
    assert not any(m.get("READY") == "1" for m in msgs)


def test_watchdog_margin_rule():
    check_watchdog_margin(2.0, 5.0)          # the shipped config and unit
    check_watchdog_margin(60.0, None)        # not under a watchdog
    with pytest.raises(ConfigError, match="WatchdogSec=5"):
        check_watchdog_margin(4.5, 5.0)
