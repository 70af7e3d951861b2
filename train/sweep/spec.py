"""The typed sweep spec, from the command line, a TOML file or a sweep's ``sweep.json``.

All three become the same raw form (field -> value and where it came from)
and go through one parser, so a bad field is a :class:`ConfigError` naming
the flag or the file and key, and nothing about Ray is imported. The spec
says *what* is swept (it is saved as ``DIR/sweep.json`` and must not change
on ``--resume``); :class:`RaySettings` say *where* it runs and may.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from echodrive.errors import ConfigError
from echodrive.sim.scenario import DEFAULT_SCENARIO
from echodrive.train.config import DEFAULT_MAX_STEPS, PRESETS
from echodrive.train.evaluate import DEFAULT_SEEDS, parse_seeds
from echodrive.train.loop import DEFAULT_CHECKPOINT_EVERY
from echodrive.train.sweep.space import (
    Distribution,
    check_grid,
    check_values,
    lookup,
    parse_distribution,
    parse_value,
    sweepable_fields,
    to_json,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

SPEC_FILE = "sweep.json"
SPEC_FORMAT = "echodrive-sweep"
SPEC_FORMAT_VERSION = 1
#: The held-out scores a trial reports, and whether higher ("max") or lower is better.
SCORES: dict[str, str] = {
    "f1": "max",  # the paper's per-episode F1 on the evaluation seeds
    "f1_progress": "max",  # F1 that counts an uncrashed episode without progress as a miss
    "collisions_per_km": "min",  # per km of progress on the continuing drives
    "collision_free_km_median": "max",  # median km of progress before the first collision
}
#: Scores that come from the continuing ("free") drives.
FREE_DRIVE_SCORES = ("collisions_per_km", "collision_free_km_median")

#: A raw spec: field -> (value as given, where it was given for messages).
Raw = dict[str, tuple[Any, str]]


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep trains and scores; every trial is one ordinary run folder."""

    algo: str
    iterations: int  # [episodes] per trial
    out: Path  # the sweep folder (absolute)
    scenario: str = DEFAULT_SCENARIO
    preset: str = "default"
    max_steps: int = DEFAULT_MAX_STEPS  # [steps] per training episode
    seeds: tuple[int, ...] = (0,)  # training seeds; every configuration runs once per seed
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()  # name -> every value
    sample: tuple[tuple[str, Distribution], ...] = ()  # name -> distribution
    num_samples: int = 1  # draws of ``sample``; each runs every grid value and seed
    sample_seed: int = 0  # seeds the draws, so a resumed sweep draws the same trials
    eval_seeds: tuple[int, ...] = tuple(parse_seeds(DEFAULT_SEEDS))  # held out from training
    free_drive: bool = True  # the continuing drives of ``echodrive evaluate``
    metric: str = "f1"  # a key of SCORES: ranks the trials and the plots' y-axis
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY  # [episodes]

    @property
    def swept(self) -> tuple[str, ...]:
        """The varied hyperparameter names, grid first."""
        return tuple(n for n, _ in self.grid) + tuple(n for n, _ in self.sample)

    @property
    def num_trials(self) -> int:
        n = self.num_samples * len(self.seeds)
        for _, values in self.grid:
            n *= len(values)
        return n

    def to_json(self) -> dict[str, Any]:
        """The ``sweep.json`` object (the folder itself stands for ``out``)."""
        return {
            "format": SPEC_FORMAT,
            "format_version": SPEC_FORMAT_VERSION,
            **{k: getattr(self, k) for k in _SCALARS},
            "seeds": list(self.seeds),
            "eval_seeds": list(self.eval_seeds),
            "grid": {n: [to_json(v) for v in values] for n, values in self.grid},
            "sample": {n: d.text for n, d in self.sample},
        }


_SCALARS = ("algo", "iterations", "scenario", "preset", "max_steps", "num_samples",
            "sample_seed", "free_drive", "metric", "checkpoint_every")  # fmt: skip


@dataclass(frozen=True)
class RaySettings:
    """Where and how the trials run; free to change between a sweep and its ``--resume``."""

    address: str | None = None  # a running Ray cluster; None: a local Ray for this sweep
    num_cpus: int | None = None  # CPUs of the local Ray; None: os.cpu_count()
    max_concurrent: int | None = None  # trials at once; None: one per CPU
    retries: int = 0  # times Tune restarts a crashed trial (from its run folder)


_RAY_FIELDS = tuple(f.name for f in fields(RaySettings))
KNOWN_KEYS = frozenset(_SCALARS) | {"out", "seeds", "eval_seeds", "grid", "sample", *_RAY_FIELDS}


def raw_from_toml(path: Path) -> Raw:
    """A TOML spec file's fields, each labelled ``FILE: key``."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the sweep spec ({exc.strerror})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return _labelled(data, str(path))


def raw_from_json(path: Path) -> Raw:
    """A sweep folder's ``sweep.json``, each field labelled ``FILE: key``."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != SPEC_FORMAT:
        raise ConfigError(f"{path}: not an echodrive sweep spec (format != {SPEC_FORMAT!r})")
    if data.get("format_version") != SPEC_FORMAT_VERSION:
        raise ConfigError(f"{path}: format_version {data.get('format_version')!r} not supported")
    data = {k: v for k, v in data.items() if k not in ("format", "format_version")}
    return _labelled(data, str(path))


def _labelled(data: dict[str, Any], source: str) -> Raw:
    unknown = sorted(set(data) - KNOWN_KEYS)
    if unknown:
        raise ConfigError(
            f"{source}: unknown field {unknown[0]!r}; known: {', '.join(sorted(KNOWN_KEYS))}"
        )
    raw: Raw = {}
    for key, value in data.items():
        if key in ("grid", "sample"):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{key}] must be a table of name = ...")
            value = {n: (v, f"{source}: {key}.{n}") for n, v in value.items()}
        raw[key] = (value, f"{source}: {key}")
    return raw


def merge(base: Raw, over: Raw) -> Raw:
    """``over`` on top of ``base``; grid and sample merge name by name."""
    out = dict(base)
    for key, (value, where) in over.items():
        if key in ("grid", "sample") and key in out:
            value = {**out[key][0], **value}
        out[key] = (value, where)
    return out


def _int(raw: tuple[Any, str], low: int) -> int:
    value, where = raw
    if isinstance(value, str):
        try:
            value = int(value.strip(), 10)
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, got {raw[0]!r}") from None
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{where}: expected an integer >= {low}, got {raw[0]!r}")
    return value


def _str(raw: tuple[Any, str]) -> str:
    if not isinstance(raw[0], str) or not raw[0].strip():
        raise ConfigError(f"{raw[1]}: expected a non-empty string, got {raw[0]!r}")
    return raw[0].strip()


def _seeds(raw: tuple[Any, str]) -> tuple[int, ...]:
    value, where = raw
    if isinstance(value, list) and all(
        isinstance(s, int) and not isinstance(s, bool) for s in value
    ):
        value = ",".join(str(s) for s in value)
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected A-B, A,B,C or a list of integers, got {value!r}")
    try:
        return tuple(parse_seeds(value))
    except ConfigError:
        raise ConfigError(
            f"{where}: {value!r} is not A-B, A,B,C or A (non-negative, no repeats)"
        ) from None


def _bool(raw: tuple[Any, str]) -> bool:
    if not isinstance(raw[0], bool):
        raise ConfigError(f"{raw[1]}: expected true or false, got {raw[0]!r}")
    return raw[0]


def build(raw: Raw) -> tuple[SweepSpec, RaySettings]:
    """Parse and check every field of ``raw``; the first problem is a ConfigError naming it."""
    from echodrive.sim import get_scenario
    from echodrive.train.learners import learner_spec

    def need(key: str, flag: str) -> tuple[Any, str]:
        if key not in raw:
            raise ConfigError(f"{flag} is required (or {key} in the spec file)")
        return raw[key]

    algo_raw = need("algo", "--algo")
    try:
        learner = learner_spec(_str(algo_raw))
    except ConfigError as exc:
        raise ConfigError(f"{algo_raw[1]}: {exc}") from None
    kw: dict[str, Any] = {
        "algo": learner.algo,
        "iterations": _int(need("iterations", "--iterations"), 1),
    }
    out, where = need("out", "--out")
    kw["out"] = Path(_str((str(out) if isinstance(out, Path) else out, where))).resolve()
    if "scenario" in raw:
        kw["scenario"] = _str(raw["scenario"])
        try:
            get_scenario(kw["scenario"])
        except ConfigError as exc:
            raise ConfigError(f"{raw['scenario'][1]}: {exc}") from None
    if "preset" in raw:
        kw["preset"] = _str(raw["preset"])
        if kw["preset"] not in PRESETS:
            raise ConfigError(
                f"{raw['preset'][1]}: unknown preset {kw['preset']!r}; "
                f"choose one of {', '.join(PRESETS)}"
            )
    for key, low in (
        ("max_steps", 1),
        ("num_samples", 1),
        ("sample_seed", 0),
        ("checkpoint_every", 1),
    ):
        if key in raw:
            kw[key] = _int(raw[key], low)
    for key in ("seeds", "eval_seeds"):
        if key in raw:
            kw[key] = _seeds(raw[key])
    if "free_drive" in raw:
        kw["free_drive"] = _bool(raw["free_drive"])
    if "metric" in raw:
        kw["metric"] = _str(raw["metric"])
        if kw["metric"] not in SCORES:
            raise ConfigError(
                f"{raw['metric'][1]}: unknown metric {kw['metric']!r}; "
                f"choose one of {', '.join(SCORES)}"
            )
    kw["grid"], kw["sample"] = _space(raw, learner, kw.get("preset", "default"))
    spec = SweepSpec(**kw)
    if not spec.free_drive and spec.metric in FREE_DRIVE_SCORES:
        raise ConfigError(
            f"metric {spec.metric} comes from the continuing drives; drop --no-free-drive"
        )
    return spec, _ray_settings(raw)


def _space(raw: Raw, learner: Any, preset: str) -> tuple[tuple, tuple]:
    """The checked grid and sample of ``raw`` for ``learner``'s hyperparameters."""
    hp_fields = sweepable_fields(learner.hyperparameters)
    defaults = learner.default_hyperparameters(preset)
    grid: dict[str, tuple[Any, ...]] = {}
    sample: dict[str, Distribution] = {}
    for key in ("grid", "sample"):
        for name, (value, where) in raw.get(key, ({}, ""))[0].items():
            field = lookup(hp_fields, name, where, learner.algo)
            if key == "sample":
                dist = parse_distribution(field, value, where)
                for end in dist.args:
                    check_values(defaults, hp_fields, {name: end}, where)
                sample[name] = dist
                continue
            items = value if isinstance(value, list) else [value]
            values = tuple(parse_value(field, v, where) for v in items)
            if not values or len(set(values)) != len(values):
                raise ConfigError(f"{where}: give distinct values, got {value!r}")
            for v in values:
                check_values(defaults, hp_fields, {name: v}, where)
            grid[name] = values
    both = sorted(set(grid) & set(sample))
    if both:
        raise ConfigError(f"{both[0]} is both in the grid and sampled; give it once")
    check_grid(defaults, hp_fields, grid, "grid")
    return tuple(grid.items()), tuple(sample.items())


def _ray_settings(raw: Raw) -> RaySettings:
    kw: dict[str, Any] = {}
    for key, low in (("num_cpus", 1), ("max_concurrent", 1), ("retries", 0)):
        if key in raw and raw[key][0] is not None:
            kw[key] = _int(raw[key], low)
    if "address" in raw and raw["address"][0] is not None:
        kw["address"] = _str(raw["address"])
        if "num_cpus" in kw:
            raise ConfigError(
                "--num-cpus sizes a local Ray; a cluster given by --address has its own"
            )
    return RaySettings(**kw)


def check_unchanged(saved: SweepSpec, given: SweepSpec, path: Path) -> None:
    """ConfigError naming the first spec field ``given`` changes from the saved ``path``."""
    for f in fields(SweepSpec):
        if getattr(saved, f.name) != getattr(given, f.name):
            raise ConfigError(
                f"{f.name} differs from {path}; a resumed sweep keeps its spec "
                "(start a new sweep in another --out to change it)"
            )


EXAMPLE_TOML = """\
# An echodrive sweep: `echodrive sweep THIS.toml`. Every field is also a flag
# (`--iterations 6000`), and flags given beside the file override it.
algo = "mlp-sarsa"          # q-learning, sarsa or mlp-sarsa
scenario = "urban"
preset = "default"          # the hyperparameters a trial starts from
iterations = 6000           # [episodes] per trial
max_steps = 1000            # [steps] per training episode
seeds = [0, 1, 2]           # training seeds: every configuration runs once per seed
eval_seeds = "10000-10019"  # the held-out seeds of `echodrive evaluate`
free_drive = true           # the continuing drives: collisions per km, collision-free km
metric = "f1"               # f1, f1_progress, collisions_per_km or collision_free_km_median
out = "runs/sweep-mlp"      # DIR (from the current folder): trials/ holds the run folders
num_samples = 4             # draws of [sample]; each draw runs every [grid] value and seed
sample_seed = 0             # the same draws again on --resume
checkpoint_every = 500      # [episodes]
# max_concurrent = 2        # trials at once (default: one per CPU)
# address = "auto"          # join a running Ray cluster (default: a local Ray for this sweep)
# retries = 1               # restarts of a crashed trial, from its run folder

[grid]                      # every value, in every combination
hidden = [128, 256]

[sample]                    # uniform, loguniform, randint, lograndint (bounds inclusive), choice
learning_rate = "loguniform:1e-4:1e-3"
"epsilon.decay_episodes" = "randint:200:1000"
"""
