"""Writes the documented default config (config/rover.yaml) from the schema itself.

Every key with its default and its ``help`` (plus range/choices) as a comment, so
the shipped file cannot drift from the dataclasses:
``python -m rover.config_doc > config/rover.yaml``.
"""
from __future__ import annotations

import dataclasses
import sys
from typing import Any, get_args, get_origin, get_type_hints

import yaml

from core.config import RoverConfig
from core.configschema import to_dict

HEADER = """\
# The rover's configuration: every key, its default and what it means.
# Loaded by `rover run --config FILE` into validated dataclasses (core/config.py):
# an unknown key, a wrong type or an out-of-range value stops the daemon with the
# key and this file named. Any key can be overridden on the command line, e.g.
# `rover run --config config/rover.yaml --run.speed-mps 0.4`.
# Generated from the schema by `python -m rover.config_doc`; edit values freely.
"""


def _scalar(v: Any) -> str:
    return yaml.safe_dump(to_dict(v), default_flow_style=True, width=10_000).strip().removesuffix("\n...").strip()


def _constraint(f: dataclasses.Field, tp: Any) -> str:
    md = f.metadata
    bits = []
    if get_origin(tp) is not None and str(get_origin(tp)).endswith("Literal"):
        bits.append("one of " + ", ".join(map(str, get_args(tp))))
    if md.get("choices"):
        bits.append("one of " + ", ".join(map(str, md["choices"])))
    if md.get("min") is not None or md.get("max") is not None:
        bits.append(f"range [{md.get('min', '')}, {md.get('max', '')}]")
    return f" ({'; '.join(bits)})" if bits else ""


def _emit(obj: Any, indent: int, out: list[str]) -> None:
    hints = get_type_hints(type(obj))
    pad = "  " * indent
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(v):
            doc = (type(v).__doc__ or "").strip().splitlines()
            out.append(f"{pad}{f.name}:" + (f"  # {doc[0]}" if doc and not doc[0].startswith(type(v).__name__ + "(") else ""))
            _emit(v, indent + 1, out)
            continue
        help_text = f.metadata.get("help") or f.name.replace("_", " ")
        out.append(f"{pad}{f.name}: {_scalar(v)}  # {help_text}{_constraint(f, tp)}")


def render() -> str:
    out: list[str] = []
    cfg = RoverConfig()
    for f in dataclasses.fields(cfg):
        out.append("")
        out.append(f"{f.name}:")
        _emit(getattr(cfg, f.name), 1, out)
    return HEADER + "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.stdout.write(render())
