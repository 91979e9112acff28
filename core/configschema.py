"""Validated dataclasses from YAML: the one mechanism every config section uses.

A section is a plain ``@dataclass`` whose fields carry their constraints in
``metadata``: ``min``/``max`` (inclusive), ``choices``, ``help``. Use :func:`opt`
to declare them. :func:`from_dict` refuses unknown keys, wrong types and
out-of-range values with the dotted key and the file named, raising
:class:`~core.errors.ConfigError`. :func:`add_overrides` builds ``argparse``
options from the same definitions, so CLIs never duplicate the schema.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

from core.errors import ConfigError

T = TypeVar("T")

_MISSING = dataclasses.MISSING


def opt(default: Any = _MISSING, *, help: str = "", min: float | None = None,
        max: float | None = None, choices: tuple | None = None,
        default_factory: Any = _MISSING) -> Any:
    """A dataclass field with validation metadata."""
    md = {"help": help, "min": min, "max": max, "choices": choices}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=md)
    return dataclasses.field(default=default, metadata=md)


# A YAML document whose aliases expand beyond this many nodes is refused: a few hundred bytes
# of nested anchors ("billion laughs") otherwise expand to gigabytes in any walk of the value.
MAX_YAML_NODES = 200_000


def _expanded_nodes(node: yaml.Node, memo: dict[int, int]) -> int:
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = 1                 # a node reached again through its own alias is counted once
    n = 1
    if isinstance(node, yaml.SequenceNode):
        n += sum(_expanded_nodes(v, memo) for v in node.value)
    elif isinstance(node, yaml.MappingNode):
        n += sum(_expanded_nodes(k, memo) + _expanded_nodes(v, memo) for k, v in node.value)
    memo[key] = n
    return n


def safe_load_bounded(text: str, source: str, max_nodes: int = MAX_YAML_NODES,
                      error: type[Exception] = ConfigError) -> Any:
    """``yaml.safe_load`` with an alias budget: the value, aliases expanded, has at most ``max_nodes`` nodes."""
    loader_cls = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    loader = loader_cls(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        n = _expanded_nodes(node, {})
        if n > max_nodes:
            raise error(f"{source}: YAML expands to more than {max_nodes} nodes "
                        f"(aliases of aliases?); refused")
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        raise error(f"{source}: malformed YAML: {e}") from e
    except RecursionError as e:
        raise error(f"{source}: YAML nested too deeply") from e
    finally:
        loader.dispose()


def _short(value: Any) -> str:
    """repr of a bad value for an error message, cut short (a value may be huge)."""
    import reprlib
    rp = reprlib.Repr()
    rp.maxstring, rp.maxother, rp.maxlist, rp.maxdict, rp.maxlevel = 60, 60, 6, 6, 3
    return rp.repr(value)


def _where(source: str | None, key: str) -> str:
    return f"{source}: key '{key}'" if source else f"key '{key}'"


def _check_value(tp: Any, value: Any, key: str, source: str | None) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_value(a, value, key, source)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{_where(source, key)}: bad value {_short(value)}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{_where(source, key)}: {_short(value)} is not one of {list(get_args(tp))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_where(source, key)}: expected a list, got {type(value).__name__}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{_where(source, key)}: expected {len(args)} items, got {len(value)}")
            return tuple(_check_value(a, v, f"{key}[{i}]", source) for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        out = [_check_value(inner, v, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{_where(source, key)}: expected a mapping, got {type(value).__name__}")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, source=source, prefix=key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_where(source, key)}: expected true/false, got {_short(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_where(source, key)}: expected an integer, got {_short(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_where(source, key)}: expected a number, got {_short(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{_where(source, key)}: {value!r} is not a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_where(source, key)}: expected a string, got {_short(value)}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{_where(source, key)}: expected a path, got {_short(value)}")
        return Path(value)
    raise ConfigError(f"{_where(source, key)}: unsupported type {tp!r}")


def _check_range(f: dataclasses.Field, value: Any, key: str, source: str | None) -> None:
    md = f.metadata
    if value is None:
        return
    if md.get("choices") is not None and value not in md["choices"]:
        raise ConfigError(f"{_where(source, key)}: {_short(value)} is not one of {list(md['choices'])}")
    if isinstance(value, float) and not math.isfinite(value):
        # comparisons with NaN are all false: without this a NaN passes every bound
        raise ConfigError(f"{_where(source, key)}: {value!r} is not a finite number")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if md.get("min") is not None and value < md["min"]:
            raise ConfigError(f"{_where(source, key)}: {_short(value)} is below the minimum {md['min']}")
        if md.get("max") is not None and value > md["max"]:
            raise ConfigError(f"{_where(source, key)}: {_short(value)} is above the maximum {md['max']}")


def from_dict(cls: type[T], data: Any, *, source: str | None = None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, validating every key and value."""
    where = prefix or "<top level>"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{_where(source, where)}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        k = unknown[0]
        full = f"{prefix}.{k}" if prefix else str(k)
        raise ConfigError(f"{_where(source, full)}: unknown key (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        full = f"{prefix}.{name}" if prefix else name
        if name in data:
            v = _check_value(hints[name], data[name], full, source)
            _check_range(f, v, full, source)
            kwargs[name] = v
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise ConfigError(f"{_where(source, full)}: required key is missing")
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{_where(source, where)}: {e}") from e
    post = getattr(obj, "validate", None)
    if callable(post):
        try:
            post()
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}" if source else str(e)) from e
    return obj


def to_dict(obj: Any) -> Any:
    """Plain YAML-safe structure of a config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def read_text_file(path: str | Path, what: str = "config file") -> str:
    """A UTF-8 text file's content; ConfigError naming the file (and ``what`` it is) when it
    cannot be read or is not UTF-8."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read {what}: {e.strerror or e}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: {what} is not UTF-8 text") from e


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file, turning every failure into a ConfigError naming the file."""
    return safe_load_bounded(read_text_file(path), str(path))


def load(cls: type[T], path: str | Path) -> T:
    return from_dict(cls, load_yaml(path), source=str(path))


def _leaves(cls: type, prefix: str = ""):
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            yield from _leaves(tp, key + ".")
        else:
            yield key, tp, f


def add_overrides(parser: argparse.ArgumentParser, cls: type) -> None:
    """Add ``--set section.key=value`` plus one ``--section.key`` option per scalar leaf."""
    group = parser.add_argument_group("configuration overrides (same keys as the YAML)")
    for key, tp, f in _leaves(cls):
        if get_origin(tp) in (list, tuple, dict):
            continue
        group.add_argument(f"--{key.replace('_', '-')}", dest=f"cfg__{key}", default=None,
                           metavar="V", help=f.metadata.get("help") or None)


def apply_overrides(data: dict, args: argparse.Namespace) -> dict:
    """Merge the ``--section.key`` values from ``args`` into the raw mapping ``data``."""
    data = dict(data or {})
    for name, raw in vars(args).items():
        if not name.startswith("cfg__") or raw is None:
            continue
        parts = name[5:].split(".")
        node = data
        for p in parts[:-1]:
            node[p] = dict(node.get(p) or {})
            node = node[p]
        node[parts[-1]] = safe_load_bounded(raw, f"--{name[5:]}")
    return data
