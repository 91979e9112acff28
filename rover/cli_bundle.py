"""`rover bundle check PATH` (exit 0 only when sound) and `rover bundle repair PATH`."""
from __future__ import annotations

import argparse
import sys

from rover.bundle_check import check_bundle
from rover.bundle_repair import repair_bundle


def _check(args: argparse.Namespace) -> int:
    bad = 0
    for path in args.paths:
        problems = check_bundle(path)
        if problems:
            bad += 1
            print(f"{path}: {len(problems)} problem(s)")
            for p in problems:
                print(f"  {p}")
        else:
            print(f"{path}: ok")
    return 1 if bad else 0


def _repair(args: argparse.Namespace) -> int:
    for path in args.paths:
        for action in repair_bundle(path):
            print(f"{path}: {action}")
        problems = check_bundle(path)
        if problems:
            print(f"{path}: still unsound after repair:", file=sys.stderr)
            for p in problems:
                print(f"  {p}", file=sys.stderr)
            return 1
        print(f"{path}: ok")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("bundle", help="verify or repair session bundles")
    sub = p.add_subparsers(dest="bundle_command", metavar="ACTION", required=True)
    c = sub.add_parser("check", help="exit 0 when the bundle reads cleanly and every hash matches")
    c.add_argument("paths", nargs="+", metavar="PATH")
    c.set_defaults(func=_check)
    r = sub.add_parser("repair", help="remove temporaries, cut torn lines, rewrite the manifest")
    r.add_argument("paths", nargs="+", metavar="PATH")
    r.set_defaults(func=_repair)
