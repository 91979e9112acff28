"""`rover doctor --config FILE [--unit FILE]`: exit 0 only when a run can start (rover.doctor)."""
from __future__ import annotations

import argparse
from pathlib import Path

from core.config import load_config
from rover.doctor import FAIL, System, run_checks


def _doctor(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    checks = run_checks(cfg, System(unit=args.unit))
    for c in checks:
        print(f"{c.status:4}  {c.name:8} {c.message}")
    failed = sum(c.status == FAIL for c in checks)
    print(f"{'a run can start' if not failed else f'{failed} problem(s): a run would not start'}")
    return 1 if failed else 0


def register(subparsers) -> None:
    d = subparsers.add_parser("doctor", help="check camera, UART, GPIO, model, disk, clock and unit before a run")
    d.add_argument("--config", type=Path, default=None, help="the vehicle's config (default: built-in defaults)")
    d.add_argument("--unit", type=Path, default=None, help="rover.service to check (default: the installed one)")
    d.set_defaults(func=_doctor)
