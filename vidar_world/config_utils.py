"""Plain dataclass configs from dicts, with errors that name the bad key."""
from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str | None = None) -> T:
    """Build dataclass `cls` from `data`, recursing into nested dataclass fields.

    Unknown keys raise `ValueError` naming the key and the known ones, so a typo
    in a config never silently falls back to a default.
    """
    where = where or cls.__name__
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown config key(s) {unknown}; known keys: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        ftype = fields[name].type
        default = fields[name].default_factory if fields[name].default_factory is not dataclasses.MISSING else None
        target = ftype if dataclasses.is_dataclass(ftype) else (type(default()) if default else None)
        if isinstance(value, dict) and target is not None and dataclasses.is_dataclass(target):
            value = from_dict(target, value, f"{where}.{name}")
        elif isinstance(value, list) and isinstance(getattr(cls, name, None), tuple):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def to_dict(cfg) -> dict[str, Any]:
    """Dataclass -> plain dict (JSON-able), the inverse of `from_dict`."""
    return dataclasses.asdict(cfg)
