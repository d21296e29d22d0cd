"""Build frozen dataclasses from YAML mappings, refusing anything unexpected.

Why hand-written and not pydantic: the schema is a handful of dataclasses, and
the error text must read exactly ``file: dotted.key: expected X, got Y`` so a
rig engineer sees the one line to fix.  Every field's type hint is the schema;
``check(...)`` in a field's metadata adds a range rule.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import re

import yaml

from hil.errors import ConfigError, Raw

__all__ = ["MAX_YAML_BYTES", "NON_NEGATIVE", "NOTHING", "POSITIVE", "between", "build", "check", "load_yaml", "Rule"]


#: the largest config file read (the shipped ones are under 10 KiB)
MAX_YAML_BYTES = 1024 * 1024


class _SafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads ``9.0e6`` as a float (YAML 1.1 wants ``9.0e+6``)."""


def _mapping_without_duplicates(loader: _SafeLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    """A YAML mapping in which a key given twice is an error (the safe loader keeps the last one silently)."""
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"key {key!r} given twice in one mapping",
                                                    key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_SafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping_without_duplicates)
_SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)$"),
    list("-+0123456789"),
)


NOTHING = Raw("nothing")


Rule = tuple[str, Callable[[Any], bool]]

POSITIVE: Rule = ("a positive number", lambda v: v > 0)
NON_NEGATIVE: Rule = ("a number >= 0", lambda v: v >= 0)


def between(lo: float, hi: float) -> Rule:
    return (f"a number in [{lo:g}, {hi:g}]", lambda v: lo <= v <= hi)


def check(*rules: Rule, length: int | None = None, parse: Callable[[Any, Any, str], Any] | None = None,
          **kw: Any) -> Any:
    """A dataclass field with range rules (applied to each element of a tuple); ``parse(value, file, key)``
    builds a field whose YAML takes several shapes (a tagged mapping) instead of its type."""
    return dataclasses.field(metadata={"rules": rules, "length": length, "parse": parse}, **kw)


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML file with a safe loader; a missing, unreadable or non-mapping file is a ConfigError."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:  # a config is a few kB; a huge file is a mistake (or an attack), not a config
            raise ConfigError(path, "(file)", f"a YAML file of at most {MAX_YAML_BYTES // 1024} KiB",
                              Raw(f"{size} bytes"))
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "(file)", "a readable YAML file", exc.strerror or str(exc)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "(file)", "a UTF-8 text file", Raw(f"byte {exc.start} is not UTF-8")) from None
    try:
        data = yaml.load(text, Loader=_SafeLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ConfigError(path, "(parse)", "YAML nested a reasonable depth", Raw("nesting beyond Python's stack")) \
            from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(parse)"
        raise ConfigError(path, where, "valid YAML", str(getattr(exc, "problem", exc))) from None
    if not isinstance(data, dict):
        raise ConfigError(path, "(top level)", "a mapping of sections", data)
    return data


def build(cls: type, data: Any, file: str | Path, key: str) -> Any:
    """Build dataclass ``cls`` from ``data``; every unknown, missing or bad key raises ConfigError."""
    if not isinstance(data, Mapping):
        raise ConfigError(file, key, f"a mapping ({cls.__name__})", data)
    hints = _type_hints(cls)
    flds = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in data:
        if name not in flds:
            known = ", ".join(sorted(flds))
            raise ConfigError(file, _join(key, str(name)), f"one of the known keys ({known})", Raw("an unknown key"))
    values = {}
    for name, fld in flds.items():
        sub = _join(key, name)
        if name not in data:
            if fld.default is not dataclasses.MISSING or fld.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(file, sub, "this key to be set", NOTHING)
        values[name] = _convert(hints[name], data[name], file, sub, fld.metadata)
    obj = cls(**values)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        for sub, expected, got in validate():
            raise ConfigError(file, _join(key, sub), expected, got)
    return obj


@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> dict[str, Any]:
    """A schema class's field types, resolved once: typing.get_type_hints compiles every string annotation
    again on each call (half the time of building a small section)."""
    return typing.get_type_hints(cls)


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _convert(tp: Any, value: Any, file: str | Path, key: str, meta: Mapping[str, Any]) -> Any:
    parse = meta.get("parse")
    if parse is not None:
        return None if value is None else parse(value, file, key)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, file, key, meta)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, file, key)
    if origin is Literal:
        if value not in args:
            raise ConfigError(file, key, "one of " + ", ".join(map(str, args)), value)
        return value
    if origin is tuple:
        length = meta.get("length")
        if not isinstance(value, list) or (length is not None and len(value) != length):
            raise ConfigError(file, key, f"a list of {length} numbers" if length else "a list", value)
        return tuple(_convert(args[0], v, file, f"{key}[{i}]", meta) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(file, key, "a mapping", value)
        return {str(k): _convert(args[1], v, file, _join(key, str(k)), meta) for k, v in value.items()}
    if tp is Any:
        return value
    given = value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, _expected_number(meta), value)
        value = float(value)
        if not math.isfinite(value):  # .inf or .nan: no bound, no duration, no gain a loop can honour
            raise ConfigError(file, key, "a finite number" + _rule_text(meta), given)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, "an integer", value)
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, "true or false", value)
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, "a string", value)
    else:  # pragma: no cover - a schema bug, not a user error
        raise TypeError(f"schema type {tp!r} at {key} is not supported")
    for expected, ok in meta.get("rules", ()):
        if not ok(value):
            raise ConfigError(file, key, expected, given)
    return value


def _expected_number(meta: Mapping[str, Any]) -> str:
    rules = meta.get("rules", ())
    return rules[0][0] if rules else "a number"


def _rule_text(meta: Mapping[str, Any]) -> str:
    rules = meta.get("rules", ())
    return f" ({rules[0][0]})" if rules else ""
