"""The one strict way to turn plain data (parsed YAML / JSON) into a config dataclass
(:func:`from_plain`), and the one way back (:func:`to_plain`).

Every place that reads a configuration from a file (``log.yaml``, ``model.yaml``, a run's
``config.yaml``, a label cache's ``config.yaml``, baseline configs) goes through
:func:`from_plain` (the configs' ``from_dict`` methods are thin calls of it), so all of
them accept and reject the same things:

- the dataclass's type hints decide what a value may be: ``bool`` only a YAML boolean
  (``true`` / ``false``, never the string ``'false'``, which Python's ``bool()`` would
  call true); ``int`` only an integer (not a bool, not ``"320"``, not ``320.0``);
  ``float`` an integer or a float, finite; ``str`` a string; ``Path`` a non-empty string;
  ``Literal[...]`` one of its values; ``tuple[X, Y]`` / ``tuple[X, ...]`` a list of that
  length and element type; ``list`` / ``dict`` / ``Mapping``; ``X | None``; nested
  dataclasses; ``Any`` anything;
- a key that is not a field is an error at every depth (a typo never falls back to the
  default silently), and so is a missing required field;
- a ``ValueError`` from the dataclass's own ``__post_init__`` value checks is reported
  under the key of that dataclass.

Errors are :class:`ConfigFieldError` (a ``ConfigError``, hence a ``UserError`` and a
``ValueError``) whose message is one line: ``SOURCE: dotted.key: problem``, e.g.
``log.yaml: vehicle.track_widht: unknown key (known: track_width, wheelbase, ...)``.

Every config written to a file (``model.yaml``, a run's ``config.yaml``, a label cache's
``config.yaml``, ``metrics.json``) is first made plain data by :func:`to_plain`, whose
output :func:`from_plain` reads back to an equal dataclass.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import numpy as np

from vstrong.utils.errors import ConfigError

T = TypeVar("T")

__all__ = ["ConfigFieldError", "describe_type", "from_plain", "join_key", "to_plain"]


class ConfigFieldError(ConfigError):
    """A config value at ``key`` is wrong; the message is ``[source: ][key: ]problem``.

    Attributes:
        key: dotted key of the value (``vehicle.track_width``, ``ontology[2].lethal``);
            empty for the document as a whole.
        problem: what is wrong, without the location.
        source: the file (or other origin) the data came from, if known.
    """

    def __init__(self, key: str, problem: str, source: str | None = None) -> None:
        self.key = key
        self.problem = problem
        self.source = source
        super().__init__(self.text())

    def located(self) -> str:
        """``key: problem`` (no source), for callers that add the file themselves."""
        return f"{self.key}: {self.problem}" if self.key else self.problem

    def text(self) -> str:
        return f"{self.source}: {self.located()}" if self.source else self.located()

    def with_source(self, source: str | os.PathLike[str] | None) -> ConfigFieldError:
        """The same error, naming ``source`` (kept when already set)."""
        if source is None or self.source is not None:
            return self
        return ConfigFieldError(self.key, self.problem, str(source))

    def with_prefix(self, prefix: str) -> ConfigFieldError:
        """The same error with ``prefix`` in front of its key (``model`` + ``input_width``)."""
        if not prefix:
            return self
        return ConfigFieldError(join_key(prefix, self.key), self.problem, self.source)


def join_key(prefix: str, name: str) -> str:
    """``prefix.name`` (``name`` alone without a prefix; ``prefix[0]`` for an index)."""
    if not prefix:
        return name
    if not name:
        return prefix
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


def from_plain(
    cls: type[T],
    data: Any,
    *,
    source: str | os.PathLike[str] | None = None,
    key: str = "",
) -> T:
    """Build dataclass ``cls`` from plain nested data, strictly (see the module docstring).

    Args:
        cls: a dataclass type.
        data: a mapping (parsed YAML / JSON); an instance of ``cls`` is returned as is.
        source: named in error messages (a file path, ``"model.yaml"``).
        key: dotted key of ``data`` inside its document, for error messages.

    Raises:
        ConfigFieldError: naming ``source`` and the dotted key of the first bad value.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"from_plain needs a dataclass type, got {cls!r}")
    try:
        return typing.cast(T, _convert(cls, data, key))
    except ConfigFieldError as e:
        raise e.with_source(source) from e.__cause__


def to_plain(value: Any) -> Any:
    """Plain data for YAML / JSON: dataclass instances and mappings become dicts (field
    order kept), lists and tuples lists, numpy arrays and scalars Python lists and numbers,
    paths strings; non-finite floats become None (JSON has no NaN)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def convert_value(
    tp: Any, value: Any, *, key: str = "", source: str | os.PathLike[str] | None = None
) -> Any:
    """Check and convert one value against a type hint (as for a dataclass field)."""
    try:
        return _convert(tp, value, key)
    except ConfigFieldError as e:
        raise e.with_source(source) from e.__cause__


# ---------------------------------------------------------------------------- internals
_NONE = type(None)
_UNION_TYPES: tuple[Any, ...] = (Union, types.UnionType)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _bad(key: str, tp: Any, value: Any) -> ConfigFieldError:
    return ConfigFieldError(key, f"expected {describe_type(tp)}, got {_show(value)}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _convert(tp: Any, value: Any, key: str) -> Any:
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _build(tp, value, key)
    origin = get_origin(tp)
    args = get_args(tp)
    if origin in _UNION_TYPES:
        return _convert_union(tp, args, value, key)
    if origin is Literal:
        for option in args:
            if type(value) is type(option) and value == option:
                return option
        raise _bad(key, tp, value)
    if tp is bool:
        if type(value) is not bool:
            raise _bad(key, tp, value)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _bad(key, tp, value)
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _bad(key, tp, value)
        if not math.isfinite(value):
            raise _bad(key, tp, value)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _bad(key, tp, value)
        return value
    if tp is _NONE or tp is None:
        if value is not None:
            raise _bad(key, _NONE, value)
        return None
    if isinstance(tp, type) and issubclass(tp, PurePath):
        if isinstance(value, PurePath):
            return tp(value)
        if not isinstance(value, str) or not value:
            raise _bad(key, tp, value)
        return tp(value)
    if tp is tuple or origin is tuple:
        return _convert_tuple(tp, args, value, key)
    if tp is list or origin is list or origin is Sequence:
        if not isinstance(value, list | tuple):
            raise _bad(key, tp, value)
        elem = args[0] if args else Any
        return [_convert(elem, v, f"{key}[{i}]") for i, v in enumerate(value)]
    if tp is dict or origin is dict or origin is Mapping:
        if not isinstance(value, Mapping):
            raise _bad(key, tp, value)
        kt, vt = args if len(args) == 2 else (Any, Any)
        out = {}
        for k, v in value.items():
            out[_convert(kt, k, key)] = _convert(vt, v, join_key(key, str(k)))
        return out
    raise TypeError(f"from_plain cannot check values of type {tp!r} (key {key!r})")


def _convert_union(tp: Any, args: tuple[Any, ...], value: Any, key: str) -> Any:
    options = [a for a in args if a is not _NONE]
    if value is None:
        if len(options) < len(args):
            return None
        raise _bad(key, tp, value)
    if len(options) == 1:
        try:
            return _convert(options[0], value, key)
        except ConfigFieldError as e:
            if e.key == key and e.problem.startswith("expected "):
                raise _bad(key, tp, value) from None  # "... or null" in the message
            raise
    deeper: list[ConfigFieldError] = []
    for option in options:
        try:
            return _convert(option, value, key)
        except ConfigFieldError as e:
            if e.key != key:
                deeper.append(e)
    if len(deeper) == 1:
        raise deeper[0]  # the one option of the right shape says what is wrong inside it
    raise _bad(key, tp, value)


def _convert_tuple(tp: Any, args: tuple[Any, ...], value: Any, key: str) -> tuple[Any, ...]:
    if not isinstance(value, list | tuple):
        raise _bad(key, tp, value)
    if not args:
        return tuple(value)
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
    if args == ((),):  # tuple[()]
        args = ()
    if len(value) != len(args):
        raise _bad(key, tp, value)
    pairs = enumerate(zip(args, value, strict=True))
    return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in pairs)


def _build(cls: type, data: Any, key: str) -> Any:
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise _bad(key, cls, data)
    hints = _hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    names = [f.name for f in fields]
    for k in data:
        if not isinstance(k, str) or k not in names:
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise ConfigFieldError(
                join_key(key, str(k)), f"unknown key ({hint}known: {', '.join(names)})"
            )
    kwargs: dict[str, Any] = {}
    for f in fields:
        sub = join_key(key, f.name)
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigFieldError(sub, "missing key")
            continue
        kwargs[f.name] = _convert(hints[f.name], data[f.name], sub)
    try:
        return cls(**kwargs)
    except ConfigFieldError as e:
        raise e.with_prefix(key) from None
    except ValueError as e:
        # The dataclass's own value checks (__post_init__): one line under its key.
        raise ConfigFieldError(key, str(e)) from e


def describe_type(tp: Any) -> str:
    """What a value of type ``tp`` must look like, for error messages ("an integer")."""
    if tp is Any:
        return "any value"
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a finite number"
    if tp is str:
        return "a string"
    if tp is _NONE or tp is None:
        return "null"
    if isinstance(tp, type) and issubclass(tp, PurePath):
        return "a path (a non-empty string)"
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        names = [f.name for f in dataclasses.fields(tp) if f.init]
        return f"a mapping with keys {', '.join(names)}"
    origin, args = get_origin(tp), get_args(tp)
    if origin in _UNION_TYPES:
        parts = [describe_type(a) for a in args if a is not _NONE]
        if len(parts) < len(args):
            parts.append("null")
        return " or ".join(parts)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if tp is tuple or origin is tuple:
        if not args:
            return "a list"
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        if len(set(args)) == 1:
            return f"a list of {len(args)} {_plural(args[0])}"
        return f"a list of {len(args)} items ({', '.join(describe_type(a) for a in args)})"
    if tp is list or origin in (list, Sequence):
        return f"a list of {_plural(args[0])}" if args else "a list"
    if tp is dict or origin in (dict, Mapping):
        return "a mapping"
    return repr(tp)


def _plural(tp: Any) -> str:
    return {bool: "booleans", int: "integers", float: "numbers", str: "strings"}.get(tp, "items")
