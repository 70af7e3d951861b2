"""The run folder: its layout, atomic writes, checkpoints and ``load_run``.

A run folder written by ``echodrive train`` holds:

- ``config.json``: ``"format": "echodrive-run"``, ``format_version``, ``algo``,
  ``scenario``, ``scenario_hash``, ``seed``, ``iterations`` (the target),
  ``max_steps``, ``preset``, ``hyperparameters``, ``bin_edges`` (tabular only,
  metres) and ``echodrive_version``.
- ``metrics.csv``: one row per finished training episode (see ``metrics.py``).
- ``summary.json``: the paper's F1 at Table 1's iterations and run totals.
- the checkpoint, named by the learner's registry entry and written by the
  learner itself: ``checkpoint.npz`` (tabular, loads with
  ``allow_pickle=False``) or ``checkpoint.pt`` (MLP-SARSA, tensors and plain
  types only, loads with ``torch.load(..., weights_only=True)``). Both start
  with the same header fields (:func:`checkpoint_header`), checked here.

Every file is written atomically (temp file in the same folder, flush, fsync,
``os.replace``), so a run killed at any instant keeps its last good checkpoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from echodrive import __version__
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.train.learners import LEARNERS, LearnerSpec, learner_spec

if TYPE_CHECKING:
    from echodrive.train.learners.networks import QNetwork

RUN_FORMAT = "echodrive-run"
RUN_FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "echodrive-checkpoint"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
#: The fields every checkpoint starts with, whatever its learner.
HEADER_FIELDS = ("format", "algo", "scenario", "scenario_hash", "iterations_done", "state_json")
_REQUIRED_CONFIG_KEYS = (
    "format",
    "format_version",
    "algo",
    "scenario",
    "scenario_hash",
    "seed",
    "iterations",
    "hyperparameters",
    "echodrive_version",
)


def checkpoint_file(algo: str) -> str:
    """The checkpoint file name of ``algo``'s run folder."""
    return learner_spec(algo).checkpoint_file


def make_config(
    *,
    algo: str,
    scenario: str,
    scenario_hash: str,
    seed: int,
    iterations: int,
    max_steps: int,
    preset: str,
    hyperparameters: dict[str, Any],
) -> dict[str, Any]:
    """The ``config.json`` object of a new run."""
    spec = learner_spec(algo)
    config: dict[str, Any] = {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "algo": algo,
        "scenario": scenario,
        "scenario_hash": scenario_hash,
        "seed": int(seed),
        "iterations": int(iterations),
        "max_steps": int(max_steps),
        "preset": preset,
        "hyperparameters": hyperparameters,
        "echodrive_version": __version__,
    }
    hp = spec.hyperparameters_from_json(hyperparameters, CONFIG_FILE)
    config.update(hp.run_config_fields())
    return config


def read_config(run_dir: str | Path) -> dict[str, Any]:
    """Read and validate ``run_dir/config.json``; ModelFormatError names what is wrong."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ModelFormatError(f"{run_dir}: no such run folder")
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise ModelFormatError(f"{path}: missing; {run_dir} is not an echodrive run folder")
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: unreadable JSON ({exc})") from None
    if not isinstance(config, dict) or config.get("format") != RUN_FORMAT:
        raise ModelFormatError(f"{path}: not an echodrive run config (format != {RUN_FORMAT!r})")
    missing = [k for k in _REQUIRED_CONFIG_KEYS if k not in config]
    if missing:
        raise ModelFormatError(f"{path}: missing fields {', '.join(missing)}")
    if config["format_version"] != RUN_FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: format_version {config['format_version']!r} is not supported "
            f"(this echodrive reads {RUN_FORMAT_VERSION})"
        )
    spec = LEARNERS.get(config["algo"])
    if spec is None:
        raise ModelFormatError(f"{path}: unknown algo {config['algo']!r}")
    typed = (("scenario", str), ("scenario_hash", str), ("seed", int), ("iterations", int))
    for key, kind in typed:
        if not isinstance(config[key], kind) or isinstance(config[key], bool):
            raise ModelFormatError(f"{path}: field {key!r} must be {kind.__name__}")
    try:
        hp = spec.hyperparameters_from_json(config["hyperparameters"], str(path))
        hp.check_run_config(config)
    except ConfigError as exc:
        raise ModelFormatError(str(exc)) from None
    return config


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint's contents: what was trained, for how long, and its payload.

    ``payload`` holds the learner's own fields (``q_table``, ``bin_edges``;
    or ``model``, ``optimizer``, ...); ``state`` is the JSON training state
    (tracker counts, RNG state) used by ``--resume``.
    """

    path: Path
    algo: str
    scenario: str
    scenario_hash: str
    iterations_done: int
    state: dict[str, Any]
    payload: dict[str, Any]


def checkpoint_header(config: dict[str, Any], iterations_done: int, state: dict[str, Any]) -> dict:
    """The fields a learner writes before its payload (``HEADER_FIELDS`` and the version)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "algo": config["algo"],
        "scenario": config["scenario"],
        "scenario_hash": config["scenario_hash"],
        "iterations_done": int(iterations_done),
        "state_json": json.dumps(state),
    }


def load_checkpoint(run_dir: str | Path, config: dict[str, Any]) -> Checkpoint:
    """Load the run's checkpoint and check it belongs to ``config`` (algo, scenario)."""
    algo = config["algo"]
    spec = learner_spec(algo)
    path = Path(run_dir) / spec.checkpoint_file
    if not path.is_file():
        others = {s.checkpoint_file for s in LEARNERS.values()} - {spec.checkpoint_file}
        found = sorted(name for name in others if (Path(run_dir) / name).is_file())
        hint = f" (found {found[0]}: from another algorithm?)" if found else ""
        raise ModelFormatError(f"{path}: missing checkpoint for algo {algo!r}{hint}")
    raw = spec.learner_class().read_checkpoint(path)
    missing = [k for k in HEADER_FIELDS if k not in raw]
    if missing:
        raise ModelFormatError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if raw["format"] != CHECKPOINT_FORMAT:
        raise ModelFormatError(f"{path}: not an echodrive checkpoint")
    if raw["algo"] != algo:
        raise ModelFormatError(
            f"{path}: checkpoint is from algo {raw['algo']!r} but config.json says {algo!r}"
        )
    for key in ("scenario", "scenario_hash"):
        if raw[key] != config[key]:
            raise ModelFormatError(
                f"{path}: checkpoint {key} {raw[key]!r} does not match config.json {config[key]!r}"
            )
    try:
        state = json.loads(raw.pop("state_json"))
    except (TypeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: corrupt training state ({exc})") from None
    done = raw.pop("iterations_done")
    if not isinstance(done, int) or done < 0:
        raise ModelFormatError(f"{path}: bad iterations_done {done!r}")
    meta = {k: raw.pop(k) for k in ("format", "algo", "scenario", "scenario_hash")}
    raw.pop("format_version", None)
    return Checkpoint(path, algo, meta["scenario"], meta["scenario_hash"], done, state, raw)


@dataclass(frozen=True)
class TrainedModel:
    """The greedy part of a checkpoint: a Q-table with its bin edges, or a Q-network.

    ``shield`` is the run's safety shield (``deploy/shield.py``), part of its
    policy: float32 ``(4, 7)`` least readings [m] per action; None (or zeros): off.
    """

    q_network: QNetwork | None = None
    q_table: np.ndarray | None = None  # (states, 4) float64
    bin_edges: np.ndarray | None = None  # float32 [m]
    shield: np.ndarray | None = None  # float32 (4, 7) [m]


@dataclass(frozen=True)
class RunArtifacts:
    """A trained run as the exporter and ``evaluate`` need it."""

    run_dir: Path
    algo: str
    config: dict[str, Any]
    scenario: str
    scenario_hash: str
    seed: int
    iterations_done: int
    q_network: QNetwork | None
    q_table: np.ndarray | None
    bin_edges: np.ndarray | None
    shield: np.ndarray | None = None  # float32 (4, 7) [m], see TrainedModel

    @property
    def learner(self) -> LearnerSpec:
        """The registry entry of the run's algorithm (``tabular``, ``export_formats``...)."""
        return learner_spec(self.algo)

    @property
    def model(self) -> TrainedModel:
        return TrainedModel(self.q_network, self.q_table, self.bin_edges, self.shield)


def load_run(run_dir: str | Path) -> RunArtifacts:
    """Load a run folder's latest checkpoint; ModelFormatError names the file and problem."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    ckpt = load_checkpoint(run_dir, config)
    model = learner_spec(ckpt.algo).learner_class().trained_model(ckpt, config)
    return RunArtifacts(
        run_dir=run_dir,
        algo=ckpt.algo,
        config=config,
        scenario=ckpt.scenario,
        scenario_hash=ckpt.scenario_hash,
        seed=int(config["seed"]),
        iterations_done=ckpt.iterations_done,
        q_network=model.q_network,
        q_table=model.q_table,
        bin_edges=model.bin_edges,
        shield=model.shield,
    )
