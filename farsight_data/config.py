"""Typed, frozen configs built from plain mappings; unknown keys are rejected.

Every stage takes one of these dataclasses. `from_mapping` is the only way configs are built from
files or CLI dictionaries, so a misspelled key is an error naming where it was found, never ignored.
"""

from __future__ import annotations

import dataclasses
import math
import textwrap
import types
import typing
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any, Literal, TypeVar, get_args, get_origin

from .errors import FarsightError

T = TypeVar("T")


INLINE = {"inline": True}
"""Field metadata: a nested config whose keys sit in its parent's table, not a sub-table of its own
(a recipe's [render] holds the render stage's config and its execution settings side by side)."""


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    """Build dataclass `cls` from `data`, rejecting unknown keys and checking simple types.

    `where` names the source (a file, a table) for the error message. A field with INLINE metadata
    takes its own keys from `data`, beside `cls`'s other fields.
    """
    if not isinstance(data, Mapping):
        raise FarsightError(f"{where}: expected a table, got {type(data).__name__}")
    owner = _table_keys(cls)
    unknown = sorted(set(data) - set(owner))
    if unknown:
        raise FarsightError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(owner))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.metadata.get("inline"):
            part = {k: v for k, v in data.items() if owner[k] == f.name}
            kwargs[f.name] = from_mapping(hints[f.name], part, where)
        elif f.name in data:
            kwargs[f.name] = _check_type(data[f.name], hints[f.name], f"{where}: field '{f.name}'")
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.name not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise FarsightError(f"{where}: missing required field(s) {', '.join(missing)}")
    try:
        return cls(**kwargs)
    except FarsightError as exc:  # a config checks itself when made: say where it came from
        raise FarsightError.about(exc.settings, f"{where}: {exc}") from None


def _table_keys(cls: type) -> dict[str, str]:
    """Every key `cls`'s table may hold -> the field of `cls` it belongs to (itself, or the INLINE
    field whose config takes it)."""
    keys: dict[str, str] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        names = _table_keys(hints[f.name]) if f.metadata.get("inline") else {f.name: f.name}
        for name in names:
            if name in keys:
                raise TypeError(f"{cls.__name__}: key {name!r} belongs to two fields")
            keys[name] = f.name
    return keys


def check_range(name: str, value: Any, lo: float, hi: float, integer: bool = False) -> None:
    """A setting's value in [lo, hi] (an integer where `integer`), or one FarsightError naming it.
    Written as `not (lo <= value <= hi)`, which NaN fails: `value < lo` is false for NaN, and
    `lo < value` true for inf, so range checks of that form let both through."""
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, int if integer else int | float):
        raise FarsightError(f"{name} must be {kind} in [{lo:g}, {hi:g}], got {value!r}")
    if not (lo <= value <= hi):
        raise FarsightError(f"{name} must be {kind} in [{lo:g}, {hi:g}], got {value!r}")


def field_default(cls: type, name: str) -> Any:
    """The default of field `name` of dataclass `cls` (click options and recipes take theirs from it)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    if f.default is dataclasses.MISSING:
        raise TypeError(f"{cls.__name__}.{name} has no default")
    return f.default


def field_choices(cls: type, name: str) -> tuple[Any, ...] | None:
    """The values a Literal field `name` of dataclass `cls` takes (also when Optional), else None:
    what the CLI offers as the option's choices."""
    hint = typing.get_type_hints(cls)[name]
    for part in (hint, *get_args(hint)):
        if get_origin(part) is Literal:
            return get_args(part)
    return None


def field_doc(cls: type, name: str) -> str | None:
    """The docstring written under field `name` in the source of dataclass `cls` (or of the class
    that declares it), as one line; None without one: what the CLI shows as the option's help."""
    import ast
    import inspect

    for owner in cls.__mro__:
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(owner)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, after in zip(body, body[1:], strict=False):
            target = getattr(stmt, "target", None)
            if isinstance(stmt, ast.AnnAssign) and isinstance(target, ast.Name) and target.id == name:
                if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
                    text = after.value.value
                    return " ".join(text.split()) if isinstance(text, str) else None
                return None
    return None


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return _jsonable(dataclasses.asdict(config))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, PurePath):  # a file a config names (build-city --labels FILE)
        return str(value)
    return value


def _check_type(value: Any, hint: Any, where: str) -> Any:
    origin = get_origin(hint)
    if origin is Literal:
        choices = get_args(hint)
        if value not in choices:
            raise FarsightError(f"{where} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_type(value, arg, where)
            except FarsightError as exc:
                errors.append(str(exc))
        raise FarsightError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise FarsightError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_type(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise FarsightError(f"{where} must have {len(args)} elements, got {len(value)}")
        return tuple(_check_type(v, a, where) for v, a in zip(value, args, strict=True))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise FarsightError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):  # TOML has nan and inf; no setting of ours means either
            raise FarsightError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise FarsightError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise FarsightError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise FarsightError(f"{where} must be a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        return from_mapping(hint, value, where)
    if origin is dict:
        if not isinstance(value, Mapping):
            raise FarsightError(f"{where} must be a table, got {value!r}")
        key_hint, value_hint = get_args(hint) or (Any, Any)
        return {
            _check_type(k, key_hint, where): _check_type(v, value_hint, f"{where}.{k}")
            for k, v in value.items()
        }
    if hint is Any:
        _check_any(value, where)
    return value


def _check_any(value: Any, where: str) -> None:
    """A value of no declared type (a model's own settings, checked by its config later) holds no
    number that is not finite."""
    if isinstance(value, float) and not math.isfinite(value):
        raise FarsightError(f"{where} must be a finite number, got {value!r}")
    if isinstance(value, Mapping):
        for k, v in value.items():
            _check_any(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for v in value:
            _check_any(v, where)
