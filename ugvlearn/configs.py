"""Config dataclasses from the JSON a run saved (``config.json``), shared by ``train`` (the
whole run), ``drive`` (the env part alone, without the training stack) and ``sweep``.

Read :func:`from_dict` first: nested dataclasses are rebuilt field by field, JSON lists become
tuples, and an unknown field is an error. :func:`upgrade_env_dict` lets a config saved before
the env options of :data:`REMOVED_ENV_OPTIONS` were removed load, when each held the value whose
behaviour remains. Imports nothing of the package.
"""

from __future__ import annotations

import dataclasses
import math
import typing

REMOVED_ENV_OPTIONS = {("reward",): "eq6", ("plan_probe",): True,
                       ("world", "sensing_fov"): 2 * math.pi, ("world", "line_of_sight"): False}
"""Env options removed after commit 08f2ded (issue 19) -> the one value whose behaviour
remains: ``reward="score"`` (the evaluation's score as a terminal reward) went, so did
``o_plan`` drawing the followed plan instead of the probe (``plan_probe=False`` with
``plan_horizon > 0``) and camera sensing (``sensing_fov`` < 2 pi, ``line_of_sight``)."""


def from_dict(cls, d: dict):
    """An instance of the dataclass ``cls`` from ``dataclasses.asdict``'s dict ``d``.

    A field whose type has its own ``from_dict`` (``sac.SACConfig``, which upgrades old
    fields) is built by it; other nested dataclasses recursively. Raises ``ValueError`` on a
    field ``cls`` does not have."""
    hints = typing.get_type_hints(cls)
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v, t = d[f.name], hints[f.name]
        if dataclasses.is_dataclass(t) and isinstance(v, dict):
            v = t.from_dict(v) if hasattr(t, "from_dict") else from_dict(t, v)
        elif isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[f.name] = v
    return cls(**kwargs)


def drop_removed(d: dict, removed: dict, since: str, what: str, exempt=()) -> dict:
    """A copy of the saved config ``d`` without the fields of ``removed`` (path tuple -> the
    one value whose behaviour remains). Each must hold that value, unless its path is in
    ``exempt``; else ``ValueError`` naming them and ``since``, the last commit that has them."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    bad = {}
    for path, kept in removed.items():
        holder = d if len(path) == 1 else d.get(path[0], {})
        if path[-1] in holder:
            value = holder.pop(path[-1])
            if value != kept and path not in exempt:
                bad[".".join(path)] = value
    if bad:
        held = ", ".join(f"{k} = {v!r}" for k, v in bad.items())
        raise ValueError(f"{what}: {list(bad)} were removed after commit {since} ({held}: "
                         "load it with that commit)")
    return d


def upgrade_env_dict(env: dict) -> dict:
    """A saved env config (dict) without the options of :data:`REMOVED_ENV_OPTIONS`, each of
    which must hold the value whose behaviour remains (``plan_probe`` may be anything when
    there is no third channel); else ``ValueError`` naming them."""
    exempt = () if env.get("plan_horizon") else (("plan_probe",),)
    return drop_removed(env, REMOVED_ENV_OPTIONS, "08f2ded", "run config", exempt)
