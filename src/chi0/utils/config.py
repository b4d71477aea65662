"""One way to build a config: frozen dataclasses, validated when built, read from JSON by `from_dict`.

The rule every `*Config` in chi0 follows:

- it is a `@dataclass(frozen=True)`; its `__post_init__` checks every field (a config that exists is a
  valid one), and may normalise a field's form while the object is being built (`coerce`: a list the
  CLI or JSON gave becomes the declared tuple) — nothing changes a config afterwards;
- a changed copy is `dataclasses.replace(cfg, field=value)`, which builds (so validates) a new one;
- a config read back from a dict (a checkpoint's `config.json`, a JSON result) goes through `from_dict`,
  which refuses keys the class does not have, naming them and the class, builds nested dataclass
  fields from their dicts, and turns JSON lists back into the tuples the fields declare. Keys that an
  old file may still hold (fields removed since) are dropped only when the caller names them.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Collection, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of a dataclass (`from __future__ import annotations` leaves strings)."""
    try:
        return typing.get_type_hints(cls)
    except NameError:  # a hint naming a type imported only for type checkers: values are then taken as given
        return {}


def _convert(hint: Any, value: Any, where: str) -> Any:
    """`value` (as JSON gives it) in the form `hint` declares: nested dataclasses and tuples rebuilt."""
    if value is None:
        return None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        for option in options:  # the first dataclass / tuple option that fits the value's shape
            if dataclasses.is_dataclass(option) and isinstance(value, Mapping):
                return from_dict(option, value, where=where)
            if typing.get_origin(option) is tuple and isinstance(value, list | tuple):
                return _convert(option, value, where)
        return value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ValueError(f"{where}: expected a mapping of {hint.__name__} fields, got {type(value).__name__}")
        return from_dict(hint, value, where=where)
    if origin is tuple and isinstance(value, list | tuple):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where) for v in value)
        if args and len(args) == len(value):
            return tuple(_convert(a, v, where) for a, v in zip(args, value, strict=True))
        return tuple(value)
    return value


def from_dict(cls: type[T], data: Mapping[str, Any], *, where: str | None = None,
              legacy: Collection[str] = (), defaults: Mapping[str, Any] | None = None) -> T:
    """Build dataclass `cls` from `data`, refusing keys it does not have (one error naming them and `cls`).

    `legacy` names keys an old file may still hold for fields removed since; they are dropped, and only
    they. `defaults` gives the values of fields an old file lacks when today's defaults differ from what
    it was built with. Nested dataclass fields are built from their dicts, lists become declared tuples;
    the class's `__post_init__` validates the result. `where` (a file, a key path) starts the error.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"from_dict: {cls!r} is not a dataclass")
    name = cls.__name__
    prefix = f"{where}: " if where else ""
    if not isinstance(data, Mapping):
        raise ValueError(f"{prefix}{name}: expected a mapping of fields, got {type(data).__name__}")
    known = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(k for k in data if k not in known and k not in legacy)
    if unknown:
        raise ValueError(f"{prefix}{name}: unknown field(s) {unknown}; expected some of {known}")
    hints = _hints(cls)
    merged = {**(defaults or {}), **{k: v for k, v in data.items() if k in known}}
    sub = f"{where}." if where else f"{name}."
    values = {k: _convert(hints.get(k, Any), v, f"{sub}{k}") for k, v in merged.items()}
    return cls(**values)


def coerce(obj: Any, name: str, value: Any) -> None:
    """Set field `name` of a frozen dataclass while it is being built (only from its `__post_init__`)."""
    object.__setattr__(obj, name, value)


def to_dict(obj: Any) -> dict[str, Any]:
    """The fields of dataclass `obj` as a JSON-ready dict (nested dataclasses as dicts; `from_dict` reads it)."""
    return dataclasses.asdict(obj)
