"""`rover run --config FILE` (the daemon) and `rover drive --sim` (one simulated inspection).

Both accept every config key as an override (``--run.speed-mps 1.0``), built from
the schema by core.configschema.add_overrides.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from rover.bundle_repair import rehash_bundle
from core.config import RoverConfig, load_config
from core.configschema import add_overrides, apply_overrides
from rover.daemon import Daemon
from core.errors import ConfigError, StateError
from rover.logsetup import setup_logging
from rover.notify import notifier_from_env
from rover.run_summary import ProgressLine, drive_summary

log = logging.getLogger(__name__)


def _load(args: argparse.Namespace, extra: dict | None = None) -> RoverConfig:
    overrides = apply_overrides(extra or {}, args)
    return load_config(args.config, overrides=overrides)


def _serve(daemon: Daemon) -> int:
    """Run the daemon in this (main) thread with SIGTERM/SIGINT ending it in order."""
    def on_signal(signum, _frame):
        daemon.request_shutdown(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return daemon.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    cfg = _load(args)
    with notifier_from_env() as notifier:
        return _serve(Daemon(cfg, notifier))


def _press_start_when_ready(daemon: Daemon, stop: threading.Event) -> None:
    while not daemon.ready.wait(0.1):
        if stop.is_set():
            return
    button = daemon.hw.sim.button
    log.info("pressing the start button")
    button.tap(0.1)


def _drive(args: argparse.Namespace) -> int:
    if not args.sim:
        raise ConfigError("rover drive needs --sim (on the vehicle, use `rover run --config FILE`)")
    setup_logging(args.log_level)
    out = Path(args.out)
    truth_tmp = out / f".sim-truth-{os.getpid()}-{time.monotonic_ns()}"
    forced = {"camera": {"backend": "sim"}, "motor": {"backend": "sim"},
              "operator": {"button": {"backend": "mock"}},
              "run": {"distance_m": args.distance, "out_dir": str(out), "autostart": False},
              "sim": {"truth_dir": str(truth_tmp)}}
    cfg = _load(args, forced)
    daemon = Daemon(cfg, notifier_from_env(), exit_after_runs=1)
    stop = threading.Event()
    presser = threading.Thread(target=_press_start_when_ready, args=(daemon, stop), name="start-button")
    presser.start()
    progress = ProgressLine(lambda: _drive_status(daemon, cfg.run.distance_m), sys.stderr, prefix="rover drive: ")
    try:
        _serve(daemon)
    finally:
        progress.close()
        stop.set()
        presser.join()
        daemon.notifier.close()
        # the camera wrote its ground truth when it closed: into the bundle, even after a fault
        _adopt_truth(daemon, truth_tmp)
    if not daemon.bundles:
        raise StateError("rover drive: stopped before the run started")
    print("rover drive: " + drive_summary(daemon.bundles[-1], progress.last), file=sys.stderr, flush=True)
    print(daemon.bundles[-1], flush=True)
    return 0


def _drive_status(daemon: Daemon, target_m: float) -> str | None:
    # one progress line: distance, frames, cracks the on-board detector has reported so far
    r = daemon.run_obj
    if r is None:
        return None
    text = f"{r.distance_m:.1f}/{target_m:g} m, {r.writer.frame_count} frames"
    counts = getattr(getattr(r.worker, "consumer", None), "detector_counts", dict)()
    if "cracks" in counts:
        text += f", {counts['cracks']} cracks so far"
    return text


def _adopt_truth(daemon: Daemon, truth_tmp: Path) -> None:
    if not truth_tmp.is_dir():
        log.warning("the simulated camera wrote no ground truth into %s", truth_tmp)
        return
    if not daemon.bundles:
        shutil.rmtree(truth_tmp)
        return
    bundle = daemon.bundles[-1]
    shutil.move(str(truth_tmp), str(bundle / "sim"))
    if (bundle / "manifest.json").is_file():
        rehash_bundle(bundle)
    log.info("simulator ground truth in %s", bundle / "sim")


def register(subparsers) -> None:
    r = subparsers.add_parser("run", help="the rover daemon (systemd starts it)")
    r.add_argument("--config", required=True, type=Path, help="YAML config, e.g. config/rover.yaml")
    r.add_argument("--log-level", default="INFO")
    add_overrides(r, RoverConfig)
    r.set_defaults(func=_run)

    d = subparsers.add_parser("drive", help="one complete inspection run in simulation")
    d.add_argument("--sim", action="store_true", help="simulated drivers (required)")
    d.add_argument("--distance", type=float, default=20.0, metavar="M", help="drive this far (odometry), m")
    d.add_argument("--out", default="runs", metavar="DIR", help="folder that receives the bundle")
    d.add_argument("--config", type=Path, default=None, help="YAML config (default: built-in defaults)")
    d.add_argument("--log-level", default="INFO")
    add_overrides(d, RoverConfig)
    d.set_defaults(func=_drive)
