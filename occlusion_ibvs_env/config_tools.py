"""Strict loading and typed checking of every configuration of the project.

One YAML loader and one field checker serve :class:`~occlusion_ibvs_env.config.EnvConfig`
and the agents' ``EvalConfig``/``TrainConfig`` (the agents import this module; it imports
nothing outside the environment package, so the dependency direction holds).

Why strict:

* YAML's "last key wins" turns a copy-paste slip (``dt`` written twice) into a silent change
  of the run; :class:`StrictLoader` refuses a repeated key in any mapping.
* ``terminate_on_success: "false"`` is a non-empty string, truthy in Python; a ``bool``
  field therefore accepts only ``true``/``false``. :func:`check_field_types` holds every
  field of a dataclass to its annotation (``bool`` only bools, ``int`` integers but not
  bools or floats, ``float`` real numbers but not bools or strings, ``tuple[float, float]``
  exactly two numbers, ``X | None`` also ``null``) and normalizes the accepted values
  (lists to tuples, integers to floats where a float is declared).
* A syntax error, a binary file, a top level that is not a mapping, a missing file: each
  becomes one :class:`ConfigError` line naming the file and the (1-based) line.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import re
import types
import typing
from collections.abc import Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import yaml


class ConfigError(ValueError):
    """A configuration value, file or option is invalid; the message names it and its value.

    Attributes:
        field: the offending field or key, when there is one (used to point at its line).
        source: the file the error was located in, once it has been (``None`` before).
    """

    def __init__(self, message: str, *, field: str | None = None, source: str | None = None):
        super().__init__(message)
        self.field = field
        self.source = source


# ---------------------------------------------------------------------- YAML
class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that raises on a key repeated within one mapping.

    Only explicit keys are compared: keys brought in by a merge (``<<: *base``) may still be
    overridden, as YAML's merge semantics intend.
    """

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in _explicit_keys(node):
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # an unhashable key: the base class reports it
                    continue
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r} (first at line {first}); each key may appear once",
                        key_node.start_mark)
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def _explicit_keys(node):
    """The ``(key, value)`` node pairs of a mapping node, merge keys (``<<``) left out."""
    return [(k, v) for k, v in node.value if k.tag != "tag:yaml.org,2002:merge"]


def load_yaml_mapping(path: str | Path, kind: str) -> tuple[dict[str, Any], dict[str, int]]:
    """The top-level mapping of the YAML file ``path`` and the 1-based line of each key.

    An empty file (or a bare ``null``) is an empty mapping.

    Args:
        path: the file.
        kind: what the file configures (``"env"``, ``"eval"``, ``"train"``), for the messages.

    Raises:
        ConfigError: one line naming the file (and the line where there is one) when the file
            is missing or unreadable, not UTF-8 text, not valid YAML, holds a duplicate key, a
            non-string top-level key, or a top level that is not a mapping.
    """
    label = f"{kind} config {str(path)!r}"
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{label} does not exist", source=str(path))
    if not p.is_file():
        raise ConfigError(f"{label} is not a file", source=str(path))
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{label} cannot be read: {e.strerror}", source=str(path)) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ConfigError(f"{label}, line {line}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                          "is it a binary file?", source=str(path)) from None
    loader = None
    try:
        loader = StrictLoader(text)  # the reader already refuses control characters
        node = loader.get_single_node()
        if node is None:
            return {}, {}
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = e.problem or e.context or "invalid YAML"
        context = f" ({e.context})" if e.context and e.problem else ""
        raise ConfigError(f"{label}{where}: {what}{context}", source=str(path)) from None
    except yaml.reader.ReaderError as e:
        line = text.count("\n", 0, e.position) + 1
        raise ConfigError(f"{label}, line {line}: character #x{e.character:04x} is not allowed in YAML; "
                          "is it a binary file?", source=str(path)) from None
    except yaml.YAMLError as e:  # any other YAML failure, still one line
        raise ConfigError(f"{label}: {' '.join(str(e).split())}", source=str(path)) from None
    finally:
        if loader is not None:
            loader.dispose()
    if data is None:
        return {}, {}
    if not isinstance(node, yaml.MappingNode) or not isinstance(data, dict):
        raise ConfigError(f"{label}, line {node.start_mark.line + 1}: the top level must be a mapping of "
                          f"key: value, got {type(data).__name__}", source=str(path))
    lines = {}
    for key_node, _ in _explicit_keys(node):
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, str):
            raise ConfigError(f"{label}, line {key_node.start_mark.line + 1}: key {key!r} is not a string",
                              source=str(path))
        lines[key] = key_node.start_mark.line + 1
    return data, lines


@contextmanager
def located_in(path: str | Path, kind: str, lines: Mapping[str, int], overridden=()):
    """Re-raise a :class:`ConfigError` not yet located with the file (and the field's line).

    A field in ``overridden`` came from a keyword override, not from the file: its error is
    left as it is, so that it does not send the user looking in the file.
    """
    try:
        yield
    except ConfigError as e:
        if e.source is not None or (e.field is not None and e.field in overridden):
            raise
        line = lines.get(e.field)
        where = f", line {line}" if line is not None else ""
        raise ConfigError(f"{kind} config {str(path)!r}{where}: {e}", field=e.field, source=str(path)) from None


def mapping_with_str_keys(values, what: str) -> dict[str, Any]:
    """``values`` as a ``dict`` after checking it is a mapping with string keys."""
    if values is None:
        return {}
    if not isinstance(values, Mapping):
        raise ConfigError(f"{what} must be a mapping of field: value, got {values!r}")
    bad = [k for k in values if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"{what} keys must be strings, got {bad[0]!r}")
    return dict(values)


# ---------------------------------------------------------------------- typed fields
class _Mismatch(Exception):
    """Internal: a value does not match an annotation.

    ``args[0]`` says what was expected; ``args[1]``, when given, what was wrong (else the
    message reports the value's type).
    """


@functools.cache
def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check_field_types(cfg) -> None:
    """Hold every field of the dataclass instance ``cfg`` to its annotation, normalizing in place.

    Accepted: ``bool`` only ``True``/``False`` (numpy bools too); ``int`` integers, not
    bools, floats or strings; ``float`` real numbers, not bools or strings (stored as
    ``float``); ``str`` strings; ``dict`` mappings; ``list`` lists; ``tuple[T, T]`` a list,
    tuple or 1-D array of exactly that many ``T`` and ``tuple[T, ...]`` of any length (stored
    as tuples); a dataclass an instance of it or a mapping of its fields (built, so its own
    checks run; an unknown key is refused); ``X | None`` also ``None``. Works on frozen
    dataclasses (the normalized value is stored with ``object.__setattr__``).

    Raises:
        ConfigError: ``"<Class>.<field> = <value> is invalid: must be <what>, got <type>"``.
    """
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        try:
            normalized = _conform(value, _hints(type(cfg))[f.name])
        except _Mismatch as m:
            what, detail = (m.args + (None,))[:2]
            detail = f" ({detail})" if detail else f", got {type(value).__name__}"
            raise ConfigError(f"{type(cfg).__name__}.{f.name} = {value!r} is invalid: must be {what}{detail}",
                              field=f.name) from None
        if normalized is not value:
            object.__setattr__(cfg, f.name, normalized)


#: Scalar annotations: ``(accepts(value), convert)``; ``convert`` returns an exact value of
#: the type unchanged (``int(5) is 5``), so only numpy scalars and ints-for-floats change.
_SCALARS = {
    bool: (lambda v: isinstance(v, (bool, np.bool_)), bool),
    int: (lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool), int),
    float: (lambda v: isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)), float),
    str: (lambda v: isinstance(v, str), str),
    dict: (lambda v: isinstance(v, dict), None),
    list: (lambda v: isinstance(v, list), None),
}


def _conform(value, tp):
    """``value`` normalized to the annotation ``tp``, or :class:`_Mismatch`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return _conform_union(value, args)
    if origin is tuple:
        return _conform_tuple(value, args)
    if dataclasses.is_dataclass(tp):
        return _conform_dataclass(value, tp)
    if tp not in _SCALARS:  # pragma: no cover - an annotation this checker does not know is a programming error
        raise TypeError(f"check_field_types does not handle the annotation {tp!r}")
    accepts, convert = _SCALARS[tp]
    if accepts(value):
        return value if convert is None else convert(value)
    raise _Mismatch(_describe(tp), _string_hint(value, tp))


def _conform_dataclass(value, tp):
    """An instance of the dataclass ``tp`` (kept) or a mapping of its fields (built and checked)."""
    if isinstance(value, tp):
        return value
    if not isinstance(value, Mapping):
        raise _Mismatch(_describe(tp))
    names = [f.name for f in dataclasses.fields(tp)]
    unknown = sorted(str(k) for k in value if k not in names)
    if unknown:
        raise _Mismatch(_describe(tp), f"unknown key(s) {unknown}; valid keys are {names}")
    try:
        return tp(**value)
    except ConfigError as e:
        raise _Mismatch(_describe(tp), str(e)) from None


def _conform_union(value, args):
    if value is None and type(None) in args:
        return None
    others = [a for a in args if a is not type(None)]
    nullable = type(None) in args
    if len(others) == 1:
        try:
            return _conform(value, others[0])
        except _Mismatch as m:
            raise _Mismatch(("null or " if nullable else "") + m.args[0], *m.args[1:]) from None
    for a in others:
        try:
            return _conform(value, a)
        except _Mismatch:
            pass
    raise _Mismatch(("null or " if nullable else "") + " or ".join(_describe(a) for a in others))


def _string_hint(value, tp) -> str | None:
    """What to write instead, when a YAML string was meant as a bool or a number."""
    if not isinstance(value, str):
        return None
    text = value.strip()
    if tp is bool and text.lower() in ("true", "false", "yes", "no", "on", "off"):
        return f"got the string {value!r}; write true or false without quotes"
    if tp in (int, float):
        try:
            float(text)
        except ValueError:
            return None
        if re.fullmatch(r"[-+]?[0-9]+[eE][-+]?[0-9]+", text):
            return (f"got the string {value!r}: YAML reads an exponent without a decimal point as a string, "
                    f"write {text.lower().replace('e', '.0e', 1)}")
        return f"got the string {value!r}; write the number without quotes"
    return None


def _conform_tuple(value, args) -> tuple:
    variadic = len(args) == 2 and args[1] is Ellipsis
    element = args[0]
    what = _describe(tuple[args])
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise _Mismatch(what)
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise _Mismatch(what)
    if not variadic and len(value) != len(args):
        raise _Mismatch(what, f"got {len(value)} items")
    out = []
    for i, v in enumerate(value):
        try:
            out.append(_conform(v, element if variadic else args[i]))
        except _Mismatch as m:
            inner = m.args[1] if len(m.args) > 1 and m.args[1] else None
            raise _Mismatch(what, f"item {i} is {v!r}: {inner}" if inner else f"item {i} is {v!r}") from None
    return tuple(out)


def _describe(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        if len(set(args)) == 1:
            return f"a list of {len(args)} {_plural(args[0])}"
        return "a list of " + ", ".join(_describe(a) for a in args)
    if dataclasses.is_dataclass(tp):
        return f"a mapping of {tp.__name__} fields"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a mapping",
            list: "a list"}.get(tp, repr(tp))


def _plural(tp) -> str:
    if dataclasses.is_dataclass(tp):
        return f"mappings of {tp.__name__} fields"
    return {bool: "bools", int: "integers", float: "numbers", str: "strings"}.get(tp, f"{_describe(tp)} items")
