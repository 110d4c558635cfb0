"""``key=value`` overrides of nested dataclass configs, as ``ugvlearn train --set`` takes them.

Read :func:`apply_override`: ``apply_override(cfg, "sac.batch_size=32")`` returns a copy of
``cfg`` with that field set; dotted keys reach nested dataclasses, and the value must fit the
type of the field's current value (:func:`_coerce`). A key that goes through a field left
``None`` whose type is a dataclass (``env.planner``: ``PlannerConfig | None``) starts from
that dataclass's defaults: ``--set env.planner.extras=false`` is the plain EGO planner.
"""

from __future__ import annotations

import dataclasses
import json
import typing


def apply_override(obj, item: str):
    """``apply_override(cfg, "sac.batch_size=32")`` -> a copy of ``cfg`` with that field set.

    The value is parsed as JSON when it can be (numbers, true/false, null, [lists]) and taken
    as a string otherwise; it must fit the type of the field's current value.
    """
    if "=" not in item:
        raise ValueError(f"override {item!r} is not of the form key=value")
    key, text = item.split("=", 1)
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    return _set_path(obj, key.strip().split("."), value, key)


def _set_path(obj, path: list, value, key: str):
    if not dataclasses.is_dataclass(obj):
        raise ValueError(f"override {key!r}: {type(obj).__name__} has no fields")
    names = {f.name for f in dataclasses.fields(obj)}
    if path[0] not in names:
        raise ValueError(f"override {key!r}: {type(obj).__name__} has no field {path[0]!r}; "
                         f"fields: {sorted(names)}")
    current = getattr(obj, path[0])
    if len(path) > 1:
        if current is None:
            current = _default_of(type(obj), path[0], key)
        new = _set_path(current, path[1:], value, key)
    else:
        new = _coerce(current, value, key)
    return dataclasses.replace(obj, **{path[0]: new})


def _coerce(current, value, key: str):
    """``value`` converted to the type of ``current`` (bool, int, float, str, tuple)."""
    if current is None or value is None:
        return value
    kind = type(current)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"override {key!r}: expected true or false, got {value!r}")
        return value
    if kind in (int, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
        if kind is int and value != int(value):
            raise ValueError(f"override {key!r}: expected an integer, got {value!r}")
        return kind(value)
    if kind is tuple and isinstance(value, list):
        return tuple(value)
    if kind is str and isinstance(value, str):
        return value
    raise ValueError(f"override {key!r}: expected a value like {current!r}, got {value!r}")


def _default_of(cls, name: str, key: str):
    """The default instance of the dataclass among field ``name``'s types (``X | None``)."""
    hint = typing.get_type_hints(cls)[name]
    kinds = [t for t in typing.get_args(hint) or (hint,) if dataclasses.is_dataclass(t)]
    if len(kinds) != 1:
        raise ValueError(f"override {key!r}: {cls.__name__}.{name} is None and has no "
                         "config type to start from")
    return kinds[0]()
