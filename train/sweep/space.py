"""Sweepable hyperparameters: their names, typed values and the Ray Tune search space.

A sweepable name is a field of the learner's typed hyperparameters
(``train/config.py``), a nested field joined by a dot: ``learning_rate``,
``epsilon.start``, ``reward.progress_per_m``, ``bin_edges_m``. Every value is
parsed to its field's type and passed through the hyperparameters' own
``validate()``, so a bad name or value is a :class:`ConfigError` naming it
before Ray starts. Bin edges are written ``0.3/0.8/1.6`` [m] on the command
line and as a list in TOML. ``torch_threads`` is not sweepable: a trial is
one CPU.

Ray is imported only by :func:`tune_param_space`.
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import math
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from echodrive.errors import ConfigError

#: Fields a sweep may not vary, and why.
FIXED = {"torch_threads": "a trial runs on one CPU, so torch uses one thread"}
#: Value kinds and the distributions each accepts (``--sample NAME=KIND:...``).
DISTRIBUTIONS = {
    "float": ("uniform", "loguniform", "choice"),
    "int": ("randint", "lograndint", "choice"),
    "bool": ("choice",),
    "str": ("choice",),
    "floats": ("choice",),
}
#: Grid combinations checked together before a sweep starts (beyond: each value alone).
MAX_CHECKED_COMBINATIONS = 10_000


@dataclass(frozen=True)
class Field:
    """One sweepable hyperparameter: its dotted name, path and value kind."""

    name: str
    path: tuple[str, ...]
    kind: str  # a key of DISTRIBUTIONS


def _kind_of(tp: Any) -> str | None:
    if tp is bool:
        return "bool"
    if tp in (int, float, str):
        return tp.__name__
    if typing.get_origin(tp) is tuple and typing.get_args(tp) == (float, Ellipsis):
        return "floats"
    return None


def sweepable_fields(hp_class: type) -> dict[str, Field]:
    """Every field of ``hp_class`` (nested dataclasses flattened) a sweep may vary."""
    out: dict[str, Field] = {}

    def walk(cls: type, prefix: tuple[str, ...]) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp, path = hints[f.name], (*prefix, f.name)
            if dataclasses.is_dataclass(tp):
                walk(tp, path)
                continue
            kind = _kind_of(tp)
            name = ".".join(path)
            if kind is not None and name not in FIXED:
                out[name] = Field(name, path, kind)

    walk(hp_class, ())
    return out


def lookup(fields: Mapping[str, Field], name: str, where: str, algo: str) -> Field:
    """The field called ``name``, or a ConfigError listing the sweepable names."""
    if name in fields:
        return fields[name]
    if name in FIXED:
        raise ConfigError(f"{where}: {name} cannot be swept ({FIXED[name]})")
    if name == "seed":
        raise ConfigError(
            f"{where}: training seeds are given with --seeds, not as a hyperparameter"
        )
    close = difflib.get_close_matches(name, list(fields), n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise ConfigError(
        f"{where}: {name!r} is not a hyperparameter of {algo}{hint}; "
        f"sweepable: {', '.join(sorted(fields))}"
    )


def _number(text: str, kind: str) -> float | int:
    value = int(text, 10) if kind == "int" else float(text)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError
    return value


def parse_value(field: Field, raw: Any, where: str) -> Any:
    """``raw`` (a command-line string or a TOML value) as a value of ``field``'s type."""
    bad = ConfigError(f"{where}: {field.name} takes {_KIND_TEXT[field.kind]}, got {raw!r}")
    kind = field.kind
    try:
        if kind == "floats":
            items = raw.split("/") if isinstance(raw, str) else raw
            if not isinstance(items, (list, tuple)) or not items:
                raise bad
            return tuple(float(_plain(x, "float", bad)) for x in items)
        return _plain(raw, kind, bad)
    except ValueError:
        raise bad from None


_KIND_TEXT = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "str": "a string",
    "floats": "a list of numbers (a/b/c on the command line)",
}
_BOOLS = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False}


def _plain(raw: Any, kind: str, bad: ConfigError) -> Any:
    if isinstance(raw, str):
        text = raw.strip()
        if kind == "str":
            return text
        if kind == "bool":
            if text.lower() not in _BOOLS:
                raise bad
            return _BOOLS[text.lower()]
        return _number(text, "float" if kind == "floats" else kind)
    if kind == "bool":
        if not isinstance(raw, bool):
            raise bad
        return raw
    if kind == "str" or isinstance(raw, bool):  # a TOML true is not a number
        raise bad
    if kind == "int":
        if not isinstance(raw, int):
            raise bad
        return raw
    if not isinstance(raw, (int, float)) or not math.isfinite(raw):
        raise bad
    return float(raw)


def coerce(field: Field, value: Any) -> Any:
    """A value Tune hands a trial (numpy scalars, lists) as ``field``'s Python type."""
    if field.kind == "floats":
        return tuple(float(x) for x in value)
    if field.kind == "bool":
        return bool(value)
    if field.kind == "int":
        return int(value)
    return float(value) if field.kind == "float" else str(value)


def with_overrides(hp: Any, fields: Mapping[str, Field], overrides: Mapping[str, Any]) -> Any:
    """``hp`` with each ``overrides`` name set (nested dataclasses replaced); not validated."""
    for name, value in overrides.items():
        hp = _replace(hp, fields[name].path, coerce(fields[name], value))
    return hp


def _replace(obj: Any, path: tuple[str, ...], value: Any) -> Any:
    if len(path) == 1:
        return dataclasses.replace(obj, **{path[0]: value})
    child = _replace(getattr(obj, path[0]), path[1:], value)
    return dataclasses.replace(obj, **{path[0]: child})


def check_values(hp: Any, fields: Mapping[str, Field], values: Mapping[str, Any], where: str):
    """ConfigError (prefixed by ``where``) unless ``hp`` with ``values`` validates."""
    try:
        with_overrides(hp, fields, values).validate()
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Distribution:
    """A ``--sample`` distribution: ``uniform:LOW:HIGH``, ``loguniform``, ``randint``,
    ``lograndint`` (integer bounds inclusive) or ``choice:A:B:...``."""

    kind: str
    args: tuple[Any, ...]
    text: str  # as the user wrote it, for sweep.json and messages

    def to_tune(self) -> Any:
        from ray import tune

        if self.kind == "choice":
            return tune.choice([list(a) if isinstance(a, tuple) else a for a in self.args])
        low, high = self.args
        if self.kind == "uniform":
            return tune.uniform(low, high)
        if self.kind == "loguniform":
            return tune.loguniform(low, high)
        # Tune's integer upper bounds are exclusive; ours are inclusive.
        if self.kind == "randint":
            return tune.randint(low, high + 1)
        return tune.lograndint(low, high + 1)

    @property
    def log_scale(self) -> bool:
        return self.kind in ("loguniform", "lograndint")


def parse_distribution(field: Field, text: Any, where: str) -> Distribution:
    """``KIND:ARG:ARG...`` for ``field``; ConfigError naming ``where`` if it is not one."""
    if not isinstance(text, str) or ":" not in text:
        raise ConfigError(f"{where}: expected KIND:LOW:HIGH or choice:A:B..., got {text!r}")
    kind, *parts = (p.strip() for p in text.split(":"))
    allowed = DISTRIBUTIONS[field.kind]
    if kind not in allowed:
        raise ConfigError(
            f"{where}: {kind!r} is not a distribution for {field.name} "
            f"({_KIND_TEXT[field.kind]}); use {', '.join(allowed)}"
        )
    if kind == "choice":
        if len(parts) < 2:
            raise ConfigError(f"{where}: choice needs at least two values, got {text!r}")
        values = tuple(parse_value(field, p, where) for p in parts)
        if len(set(values)) != len(values):
            raise ConfigError(f"{where}: choice values repeat in {text!r}")
        return Distribution(kind, values, text)
    if len(parts) != 2:
        raise ConfigError(f"{where}: {kind} needs LOW:HIGH, got {text!r}")
    low, high = (parse_value(field, p, where) for p in parts)
    if not low < high:
        raise ConfigError(f"{where}: LOW must be below HIGH, got {text!r}")
    if kind == "loguniform" and low <= 0:
        raise ConfigError(f"{where}: loguniform needs LOW > 0")
    if kind == "lograndint" and low < 1:
        raise ConfigError(f"{where}: lograndint needs LOW >= 1")
    return Distribution(kind, (low, high), text)


def check_grid(hp: Any, fields: Mapping[str, Field], grid: Mapping[str, tuple], label: str):
    """Every grid combination validates together (up to ``MAX_CHECKED_COMBINATIONS``)."""
    names = list(grid)
    combos = itertools.product(*(grid[n] for n in names))
    for values in itertools.islice(combos, MAX_CHECKED_COMBINATIONS):
        picked = dict(zip(names, values, strict=True))
        shown = " ".join(f"{n}={format_value(v)}" for n, v in picked.items())
        check_values(hp, fields, picked, f"{label} combination {shown}")


def format_value(value: Any) -> str:
    """A value as written on the command line (bin edges as a/b/c)."""
    if isinstance(value, (tuple, list)):
        return "/".join(format_value(v) for v in value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def to_json(value: Any) -> Any:
    """A parsed value in JSON (and Tune config) form: tuples become lists."""
    return list(value) if isinstance(value, tuple) else value


def tune_param_space(
    seeds: Iterable[int], grid: Mapping[str, tuple], sample: Mapping[str, Distribution]
) -> dict[str, Any]:
    """The Tune ``param_space``: a grid over seeds and ``grid``, draws from ``sample``."""
    from ray import tune

    space: dict[str, Any] = {"seed": tune.grid_search([int(s) for s in seeds])}
    for name, values in grid.items():
        space[name] = tune.grid_search([to_json(v) for v in values])
    for name, dist in sample.items():
        space[name] = dist.to_tune()
    return space
