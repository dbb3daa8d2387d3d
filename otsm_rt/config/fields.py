"""The error type, the hashable mapping and the field validators every config section uses.

The validators raise :class:`_FieldError` with the key relative to the dataclass being built;
the loader re-keys it to the dotted YAML path and names the file.
"""

from __future__ import annotations

import contextlib
import difflib
import math
import numbers
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
class ConfigError(ValueError):
    """A configuration problem, located by file and dotted key.

    ``file`` is None for a config built in code (shown as ``<config>``); ``line`` is the YAML line
    of the offending key when known (it is then also part of ``message``).
    """

    def __init__(self, file: str | Path | None, key: str, message: str,
                 line: int | None = None) -> None:
        self.file = None if file is None else str(file)
        self.key = key
        self.message = message
        self.line = line
        super().__init__(self.file, key, message)

    def __str__(self) -> str:
        file = self.file if self.file is not None else "<config>"
        return f"{file}: {self.key}: {self.message}"

    def __reduce__(self):  # picklable across the bench's processes
        return (self.__class__, (self.file, self.key, self.message, self.line))


class _FieldError(ConfigError):
    """Raised by ``__post_init__``: key relative to the dataclass, re-keyed by the loader."""


def _fail(key: str, message: str) -> None:
    raise _FieldError(None, key, message)


# --------------------------------------------------------------------------------------------
# Hashable mapping (bus.options) -- keeps the configs hashable and immutable
# --------------------------------------------------------------------------------------------
class FrozenDict(Mapping):
    """Immutable, hashable str-keyed mapping; ``**fd`` works (python-can kwargs)."""

    __slots__ = ("_d", "_h")

    def __init__(self, data: Mapping[str, Any] | Iterable[tuple[str, Any]] = ()) -> None:
        self._d = {k: _freeze(v) for k, v in dict(data).items()}
        self._h: int | None = None

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        if self._h is None:
            self._h = hash(frozenset(self._d.items()))
        return self._h

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Mapping):
            return dict(self._d) == dict(other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"FrozenDict({self._d!r})"

    def __reduce__(self):
        return (FrozenDict, (self._d,))


def _freeze(v: Any) -> Any:
    if isinstance(v, Mapping) and not isinstance(v, FrozenDict):
        return FrozenDict(v)
    if isinstance(v, list | tuple):
        return tuple(_freeze(x) for x in v)
    return v


# --------------------------------------------------------------------------------------------
# Field validators (raise _FieldError with the field-relative key)
# --------------------------------------------------------------------------------------------
def _desc(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, str):
        hint = ""
        with contextlib.suppress(ValueError):
            float(v)
            hint = " (a quoted number? remove the quotes)"
        return f"string {v!r}{hint}"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, list | tuple):
        return "a list"
    return f"{type(v).__name__} {v!r}"


def _num(v: Any, key: str) -> float:
    """A finite real number as a plain float; bool is not a number, int is accepted."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        _fail(key, f"expected a number, got {_desc(v)}")
    try:
        f = float(v)
    except OverflowError:
        _fail(key, f"number out of range: {v!r}")
    if not math.isfinite(f):
        _fail(key, f"must be finite, got {f}")
    return f


def _num_opt(v: Any, key: str) -> float | None:
    return None if v is None else _num(v, key)


def _positive(v: Any, key: str, why: str = "") -> float:
    f = _num(v, key)
    if f <= 0.0:
        _fail(key, f"must be > 0, got {f:g}{why}")
    return f


def _nonneg(v: Any, key: str) -> float:
    f = _num(v, key)
    if f < 0.0:
        _fail(key, f"must be >= 0, got {f:g}")
    return f


def _fraction(v: Any, key: str) -> float:
    f = _num(v, key)
    if not 0.0 <= f <= 1.0:
        _fail(key, f"is a probability, must be in [0, 1], got {f:g}")
    return f


def _int(v: Any, key: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        _fail(key, f"expected an integer, got {_desc(v)}")
    i = int(v)
    if lo is not None and i < lo or hi is not None and i > hi:
        if hi is None:
            _fail(key, f"must be >= {lo}, got {i}")
        _fail(key, f"must be in {lo}..{hi}, got {i}")
    return i


def _int_opt(v: Any, key: str, lo: int | None = None, hi: int | None = None) -> int | None:
    return None if v is None else _int(v, key, lo, hi)


def _bool(v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        _fail(key, f"expected true or false, got {_desc(v)}")
    return v


def _str(v: Any, key: str, allow_empty: bool = False) -> str:
    if not isinstance(v, str):
        _fail(key, f"expected a string, got {_desc(v)}")
    if not allow_empty and not v.strip():
        _fail(key, "must not be empty")
    return v


def _choice(v: Any, key: str, choices: tuple[str, ...],
            bool_alias: Mapping[bool, str] | None = None) -> str:
    """One of *choices*. *bool_alias* maps YAML 1.1 ``off``/``true`` (read as bools) back."""
    if isinstance(v, bool) and bool_alias and v in bool_alias:
        return bool_alias[v]
    if not isinstance(v, str) or v not in choices:
        hint = ""
        if isinstance(v, str):
            close = difflib.get_close_matches(v, choices, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
        _fail(key, f"must be one of {', '.join(choices)}; got {_desc(v)}{hint}")
    return v


def _instance(v: Any, key: str, cls: type) -> Any:
    if not isinstance(v, cls):
        _fail(key, f"expected a {cls.__name__}, got {type(v).__name__}")
    return v


def _rekey(e: _FieldError, prefix: str) -> _FieldError:
    return _FieldError(None, _join(prefix, e.key), e.message)


_set = object.__setattr__


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _sub(obj: Any, name: str, cls: type) -> None:
    """Validate a nested config instance (re-checked: it may come from dataclasses.replace)."""
    _instance(getattr(obj, name), name, cls)

