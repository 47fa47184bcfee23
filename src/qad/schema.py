"""One validation layer for the configuration dataclasses: types from the annotations, ranges and choices
from a rule table declared next to each dataclass.

``check_fields(obj, rules)`` checks every field of a dataclass instance ``obj`` (``check_dict(cls, data,
rules)`` a dict of some of its fields) against its type annotation — ``bool`` is a bool, ``int`` an int and
not a bool, ``float`` a finite int or float, ``str`` a string, ``tuple[str, ...]`` a list or tuple of strings
(a bare string is refused), ``dict[str, float]`` an object of string keys and number values, ``X | None``
either — and then against ``rules[name]``, a ``Rule`` (``at_least(1)``, ``above(0)``, ``between(0, 1)``,
``one_of(...)``, ``not_empty()``, ``each(rule)``, ``keys_in(...)``, ``values(rule)``, ``every(...)``). A rule is not
applied to ``None`` (the annotation says whether ``None`` is allowed). The first failure is a one-line ``ConfigError``:
``SOURCE: FIELD VALUE: expected WHAT``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Callable

from .errors import ConfigError


class Rule:
    """A check of one value (already of the annotated type) and the words for what it expects."""

    def __init__(self, test: Callable[[Any], bool], expected: str, numeric: bool = False, choice: bool = False):
        self.test = test
        self.expected = expected
        self.numeric = numeric  # a range: the message starts with the type's words ("an integer >= 1")
        self.choice = choice  # a closed set of values: the message is the set alone

    def __call__(self, value) -> bool:
        return bool(self.test(value))


def at_least(lo) -> Rule:
    return Rule(lambda v: v >= lo, f">= {lo}", numeric=True)


def above(lo) -> Rule:
    return Rule(lambda v: v > lo, f"> {lo}", numeric=True)


def between(lo, hi, hi_open: bool = False, lo_open: bool = False) -> Rule:
    """``lo <= v <= hi`` (``<`` at an open end)."""

    def test(v):
        return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)

    return Rule(test, f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}", numeric=True)


def one_of(*choices) -> Rule:
    return Rule(lambda v: v in choices, "one of " + ", ".join(_show(c) for c in choices), choice=True)


def not_empty() -> Rule:
    return Rule(lambda v: len(v) > 0, "not empty")


def each(rule: Rule) -> Rule:
    """Every element of a list/tuple passes ``rule``."""
    return Rule(lambda v: all(rule(x) for x in v), f"each {rule.expected}")


def distinct() -> Rule:
    """No element of a list/tuple given twice (a split validated twice, an NTD branch counted twice)."""
    return Rule(lambda v: len(set(v)) == len(v), "each given once")


def keys_in(*choices) -> Rule:
    return Rule(lambda v: set(v) <= set(choices), "keys among " + ", ".join(_show(c) for c in choices))


def values(rule: Rule) -> Rule:
    """Every value of a dict passes ``rule``."""
    return Rule(lambda v: all(rule(x) for x in v.values()), f"values {rule.expected}")


def every(*rules: Rule) -> Rule:
    """All of ``rules`` (the message names them all)."""
    return Rule(lambda v: all(r(v) for r in rules), "; ".join(r.expected for r in rules))


def _show(value) -> str:
    """A value as the user wrote it (JSON spelling), cut short."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _arms(tp) -> tuple | None:
    """The arms of ``X | Y`` / ``Optional[X]``; None for a type that is not a union."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        return typing.get_args(tp)
    return None


def type_ok(value, tp) -> bool:
    """Whether ``value`` (as JSON or Python gives it) is of the annotated type ``tp``."""
    arms = _arms(tp)
    if arms is not None:
        return any(type_ok(value, arm) for arm in arms)
    if tp is type(None):
        return value is None
    if tp is Any:
        return True
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if tp is str:
        return isinstance(value, str)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(type_ok(x, args[0]) for x in value)
        return len(args) == len(value) and all(type_ok(x, a) for x, a in zip(value, args))
    if origin is list:
        return isinstance(value, (list, tuple)) and all(type_ok(x, args[0]) for x in value)
    if origin is dict:
        return isinstance(value, dict) and all(type_ok(k, args[0]) and type_ok(v, args[1]) for k, v in value.items())
    if isinstance(tp, type):
        return isinstance(value, tp)
    raise TypeError(f"qad.schema: unsupported annotation {tp!r}")


def describe(tp) -> str:
    """Words for the annotated type ``tp``."""
    arms = _arms(tp)
    if arms is not None:
        return " or ".join(describe(arm) for arm in arms)
    if tp is type(None):
        return "null"
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a finite number"
    if tp is str:
        return "a string"
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (tuple, list):
        return f"a list of {_plural(args[0])}"
    if origin is dict:
        return f"an object of {_plural(args[0])} to {_plural(args[1])}"
    return getattr(tp, "__name__", str(tp))


def _plural(tp) -> str:
    return {str: "strings", int: "integers", float: "finite numbers", bool: "booleans"}.get(tp, describe(tp))


_HINTS: dict[type, dict] = {}


def field_types(cls) -> dict[str, Any]:
    """The resolved annotation of each dataclass field of ``cls`` (string annotations evaluated once)."""
    if cls not in _HINTS:
        hints = typing.get_type_hints(cls)
        _HINTS[cls] = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    return _HINTS[cls]


def check_value(name: str, value, tp, rule: Rule | None = None, source: str | None = None) -> None:
    """One field: its type, then its rule (not applied to None)."""
    bad_type = not type_ok(value, tp)
    if bad_type or (rule is not None and value is not None and not rule(value)):
        arms = [a for a in (_arms(tp) or (tp,)) if a is not type(None)]
        words = " or ".join(describe(a) for a in arms)
        if rule is not None and rule.choice:
            words = rule.expected
        elif rule is not None:
            words = f"{words} {rule.expected}" if rule.numeric and len(arms) == 1 else f"{words} ({rule.expected})"
        expected = f"null or {words}" if type_ok(None, tp) else words
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}{name} {_show(value)}: expected {expected}")


def check_dict(cls, data: dict, rules: dict[str, Rule] | None = None, source: str | None = None) -> None:
    """The fields present in ``data`` against ``cls``'s annotations and ``rules``; unknown names are an error."""
    where = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}expected a JSON object of {cls.__name__} fields, got {_show(data)}")
    hints = field_types(cls)
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise ConfigError(f"{where}unknown field(s) {', '.join(unknown)} (known: {', '.join(hints)})")
    rules = rules or {}
    for name, value in data.items():
        check_value(name, value, hints[name], rules.get(name), source)


def check_fields(obj, rules: dict[str, Rule] | None = None, source: str | None = None) -> None:
    """Every field of the dataclass instance ``obj``."""
    rules = rules or {}
    for name, tp in field_types(type(obj)).items():
        check_value(name, getattr(obj, name), tp, rules.get(name), source)
