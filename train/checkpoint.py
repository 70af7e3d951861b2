"""The run folder: its layout, atomic writes, checkpoints and ``load_run``.

A run folder written by ``echodrive train`` holds:

- ``config.json``: ``"format": "echodrive-run"``, ``format_version``, ``algo``,
  ``scenario``, ``scenario_hash``, ``seed``, ``iterations`` (the target),
  ``max_steps``, ``preset``, ``hyperparameters``, ``bin_edges`` (tabular only,
  metres) and ``echodrive_version``.
- ``metrics.csv``: one row per finished training episode (see ``metrics.py``).
- ``summary.json``: the paper's F1 at Table 1's iterations and run totals.
- ``checkpoint.npz`` (tabular, load with ``allow_pickle=False``) or
  ``checkpoint.pt`` (MLP-SARSA, tensors and plain types only, load with
  ``torch.load(..., weights_only=True)``).

Every file is written atomically (temp file in the same folder, flush, fsync,
``os.replace``), so a run killed at any instant keeps its last good checkpoint.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from echodrive import __version__
from echodrive.atomic import atomic_write_bytes
from echodrive.deploy.discretize import num_states, validate_edges
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import Action
from echodrive.train.config import ALGOS, TABULAR_ALGOS, hyperparameters_from_json

if TYPE_CHECKING:
    from echodrive.train.networks import QNetwork

RUN_FORMAT = "echodrive-run"
RUN_FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "echodrive-checkpoint"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
TABULAR_CHECKPOINT = "checkpoint.npz"
MLP_CHECKPOINT = "checkpoint.pt"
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
    return TABULAR_CHECKPOINT if algo in TABULAR_ALGOS else MLP_CHECKPOINT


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
    if algo in TABULAR_ALGOS:
        config["bin_edges"] = list(hyperparameters["bin_edges_m"])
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
    algo = config["algo"]
    if algo not in ALGOS:
        raise ModelFormatError(f"{path}: unknown algo {algo!r}")
    typed = (("scenario", str), ("scenario_hash", str), ("seed", int), ("iterations", int))
    for key, kind in typed:
        if not isinstance(config[key], kind) or isinstance(config[key], bool):
            raise ModelFormatError(f"{path}: field {key!r} must be {kind.__name__}")
    try:
        hyperparameters_from_json(algo, config["hyperparameters"], str(path))
        if algo in TABULAR_ALGOS:
            validate_edges(config.get("bin_edges"))
    except ConfigError as exc:
        raise ModelFormatError(str(exc)) from None
    return config


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint's contents: what was trained, for how long, and its payload.

    ``payload`` holds the learner's arrays (``q_table``, ``bin_edges``) or the
    torch dict (``model``, ``optimizer``, ...); ``state`` is the JSON training
    state (tracker counts, RNG state) used by ``--resume``.
    """

    path: Path
    algo: str
    scenario: str
    scenario_hash: str
    iterations_done: int
    state: dict[str, Any]
    payload: dict[str, Any]


def save_tabular_checkpoint(
    run_dir: str | Path,
    *,
    config: dict[str, Any],
    iterations_done: int,
    q_table: np.ndarray,
    bin_edges: np.ndarray,
    state: dict[str, Any],
) -> Path:
    """Atomically write ``checkpoint.npz`` (plain arrays only: loads without pickle)."""
    path = Path(run_dir) / TABULAR_CHECKPOINT
    buf = io.BytesIO()
    np.savez(
        buf,
        format=np.array(CHECKPOINT_FORMAT),
        format_version=np.array(RUN_FORMAT_VERSION, dtype=np.int64),
        algo=np.array(config["algo"]),
        scenario=np.array(config["scenario"]),
        scenario_hash=np.array(config["scenario_hash"]),
        iterations_done=np.array(iterations_done, dtype=np.int64),
        q_table=np.asarray(q_table, dtype=np.float64),
        bin_edges=np.asarray(bin_edges, dtype=np.float32),
        state_json=np.array(json.dumps(state)),
    )
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_mlp_checkpoint(
    run_dir: str | Path,
    *,
    config: dict[str, Any],
    iterations_done: int,
    payload: dict[str, Any],
    state: dict[str, Any],
) -> Path:
    """Atomically write ``checkpoint.pt``; ``payload`` must hold only tensors and plain types."""
    import torch

    path = Path(run_dir) / MLP_CHECKPOINT
    obj = {
        "format": CHECKPOINT_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "algo": config["algo"],
        "scenario": config["scenario"],
        "scenario_hash": config["scenario_hash"],
        "iterations_done": int(iterations_done),
        "state_json": json.dumps(state),
        **payload,
    }
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _read_npz(path: Path) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as data:
            raw = {k: data[k] for k in data.files}
    except Exception as exc:  # corrupt zip, truncated member, pickled object arrays...
        raise ModelFormatError(f"{path}: corrupt or unreadable checkpoint ({exc})") from None
    needed = ("format", "algo", "scenario", "scenario_hash", "iterations_done", "q_table")
    missing = [k for k in (*needed, "bin_edges", "state_json") if k not in raw]
    if missing:
        raise ModelFormatError(f"{path}: checkpoint lacks {', '.join(missing)}")
    out: dict[str, Any] = {k: raw[k] for k in ("q_table", "bin_edges")}
    for key in ("format", "algo", "scenario", "scenario_hash", "state_json"):
        if raw[key].dtype.kind != "U" or raw[key].ndim != 0:
            raise ModelFormatError(f"{path}: field {key!r} is not a string")
        out[key] = str(raw[key])
    out["iterations_done"] = int(raw["iterations_done"])
    return out


def _read_pt(path: Path) -> dict[str, Any]:
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for foreign objects, zip errors if truncated
        raise ModelFormatError(f"{path}: corrupt or unsafe checkpoint ({exc})") from None
    if not isinstance(obj, dict):
        raise ModelFormatError(f"{path}: checkpoint is not a dict")
    missing = [k for k in ("format", "algo", "scenario", "scenario_hash", "model") if k not in obj]
    if missing or "iterations_done" not in obj or "state_json" not in obj:
        raise ModelFormatError(f"{path}: checkpoint lacks {', '.join(missing) or 'state'}")
    return obj


def load_checkpoint(run_dir: str | Path, config: dict[str, Any]) -> Checkpoint:
    """Load the run's checkpoint and check it belongs to ``config`` (algo, scenario)."""
    algo = config["algo"]
    path = Path(run_dir) / checkpoint_file(algo)
    if not path.is_file():
        other = Path(run_dir) / checkpoint_file("mlp-sarsa" if algo in TABULAR_ALGOS else "sarsa")
        hint = f" (found {other.name}: from another algorithm?)" if other.is_file() else ""
        raise ModelFormatError(f"{path}: missing checkpoint for algo {algo!r}{hint}")
    raw = _read_npz(path) if algo in TABULAR_ALGOS else _read_pt(path)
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


def check_q_table(path: Path, q_table: np.ndarray, bin_edges: np.ndarray) -> np.ndarray:
    """Validate a Q-table's shape against its bin edges; return it as float64."""
    if q_table.dtype.kind != "f" or q_table.shape != (num_states(bin_edges), len(Action)):
        raise ModelFormatError(
            f"{path}: q_table has shape {q_table.shape} dtype {q_table.dtype}, expected float "
            f"({num_states(bin_edges)}, {len(Action)}) for {len(bin_edges)} bin edges"
        )
    if not np.all(np.isfinite(q_table)):
        raise ModelFormatError(f"{path}: q_table contains NaN or infinite values")
    return q_table.astype(np.float64, copy=False)


def build_q_network(path: Path, payload: dict[str, Any]) -> QNetwork:
    """The QNetwork stored in a checkpoint payload, in eval mode on the CPU."""
    from echodrive.train.networks import QNetwork

    hidden = payload.get("hidden")
    if not isinstance(hidden, int) or hidden <= 0:
        raise ModelFormatError(f"{path}: bad or missing 'hidden' size {hidden!r}")
    net = QNetwork(hidden=hidden)
    try:
        net.load_state_dict(payload["model"], strict=True)
    except (RuntimeError, TypeError, KeyError, AttributeError) as exc:
        raise ModelFormatError(f"{path}: model weights do not fit QNetwork ({exc})") from None
    return net.eval()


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


def load_run(run_dir: str | Path) -> RunArtifacts:
    """Load a run folder's latest checkpoint; ModelFormatError names the file and problem."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    ckpt = load_checkpoint(run_dir, config)
    q_network = q_table = bin_edges = None
    if ckpt.algo in TABULAR_ALGOS:
        bin_edges = np.asarray(ckpt.payload["bin_edges"], dtype=np.float32)
        try:
            validate_edges(bin_edges)
        except ConfigError as exc:
            raise ModelFormatError(f"{ckpt.path}: {exc}") from None
        if not np.array_equal(bin_edges, np.asarray(config["bin_edges"], dtype=np.float32)):
            raise ModelFormatError(f"{ckpt.path}: bin_edges differ from config.json")
        q_table = check_q_table(ckpt.path, ckpt.payload["q_table"], bin_edges)
    else:
        q_network = build_q_network(ckpt.path, ckpt.payload)
    return RunArtifacts(
        run_dir=run_dir,
        algo=ckpt.algo,
        config=config,
        scenario=ckpt.scenario,
        scenario_hash=ckpt.scenario_hash,
        seed=int(config["seed"]),
        iterations_done=ckpt.iterations_done,
        q_network=q_network,
        q_table=q_table,
        bin_edges=bin_edges,
    )
