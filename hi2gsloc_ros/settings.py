"""Settings dataclasses from dicts (YAML files, ROS parameters): the one way every config of the project is built.

``settings_from_dict(cls, d)`` returns ``cls()`` with the keys of ``d`` overriding its defaults. Nested dataclass
fields take nested dicts. Unknown keys are an error naming the known ones; numbers are coerced to the field's
type (YAML and ROS hand ints for floats, and e.g. 3.0 for an int is accepted when integral); a bool field takes
only a bool. Imports nothing from the package (any layer may use it).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


class SettingsError(ValueError):
    """A settings dict does not fit its dataclass; the message names the dotted key."""


def _coerce(where: str, ref: Any, v: Any) -> Any:
    """``v`` converted to the type of the default ``ref``; raises SettingsError naming ``where``."""
    try:
        if isinstance(ref, bool):
            if not isinstance(v, bool):
                raise TypeError
        elif isinstance(ref, int):
            if isinstance(v, bool) or float(v) != int(float(v)):
                raise TypeError
            v = int(float(v))
        elif isinstance(ref, float):
            if isinstance(v, bool):
                raise TypeError
            v = float(v)
        elif isinstance(ref, str):
            if not isinstance(v, str):
                raise TypeError
        elif isinstance(ref, (list, tuple)):
            if not isinstance(v, (list, tuple)):
                raise TypeError
            v = type(ref)(v)
    except (TypeError, ValueError):
        raise SettingsError(f"{where} must be a {type(ref).__name__}, got {v!r}") from None
    return v


def settings_from_dict(cls: type[T], d: dict | None, error: type[Exception] = SettingsError,
                       where: str | None = None) -> T:
    """``cls`` (a dataclass whose fields all have defaults) with the values of ``d`` (nested dicts for nested
    dataclass fields). Errors are raised as ``error`` (a ValueError subclass of the caller's) with the key path."""
    name = where or cls.__name__
    if d is not None and not isinstance(d, dict):
        raise error(f"{name} must be a mapping, got {type(d).__name__}")
    d = dict(d or {})
    known = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise error(f"unknown {name} key(s) {unknown}; known: {sorted(known)}")
    defaults = cls()
    kw: dict[str, Any] = {}
    for k, v in d.items():
        ref = getattr(defaults, k)
        if dataclasses.is_dataclass(ref):
            if not isinstance(v, dict):
                raise error(f"{name}.{k} is a section: give a mapping, got {v!r}")
            kw[k] = settings_from_dict(type(ref), v, error, f"{name}.{k}")
            continue
        try:
            kw[k] = _coerce(f"{name}.{k}", ref, v)
        except SettingsError as e:
            raise error(str(e)) from None
    return cls(**kw)


def settings_to_dict(obj: Any) -> dict:
    """A settings dataclass as a (nested) dict of plain values; ``settings_from_dict`` inverts it."""
    return dataclasses.asdict(obj)
