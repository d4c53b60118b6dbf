"""Override values checked against the type of the field they replace, so `--set lr=oops` names the field and the
type it expects instead of failing later inside a comparison."""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any


def _kind(like: Any) -> str:
    if isinstance(like, bool):
        return "true or false"
    if isinstance(like, int):
        return "an integer"
    if isinstance(like, float):
        return "a number"
    if isinstance(like, str):
        return "a string"
    if isinstance(like, tuple):
        inner = _kind(like[0]).removeprefix("an ").removeprefix("a ") if like else "value"
        return f"a comma-separated list of {inner}s"
    return type(like).__name__


def coerce(name: str, value: Any, like: Any) -> Any:
    """`value` as the type of `like` (the field's current value): an int where an int is, a float where a number is
    (an int is accepted), a tuple where a list is (a single item becomes a 1-tuple). A value of another type is a
    ValueError naming `name` and the expected type. Fields of other types (nested configs) pass through."""
    def bad() -> ValueError:
        return ValueError(f"option {name!r} expects {_kind(like)}, got {value!r}")

    if isinstance(like, bool):
        if not isinstance(value, bool):
            raise bad()
        return value
    if isinstance(like, int):
        if isinstance(value, Real) and not isinstance(value, Integral) and float(value).is_integer():
            value = int(value)  # '3e7' parses as a float
        if isinstance(value, bool) or not isinstance(value, Integral):
            raise bad()
        return int(value)
    if isinstance(like, float):
        if isinstance(value, bool) or not isinstance(value, Real):
            raise bad()
        return float(value)
    if isinstance(like, str):
        if not isinstance(value, str):
            raise bad()
        return value
    if isinstance(like, tuple):
        items = tuple(value) if isinstance(value, (tuple, list)) else (value,)
        if like:
            try:
                return tuple(coerce(name, v, like[0]) for v in items)
            except ValueError:
                raise bad() from None
        return items
    return value
