"""The model files: their names, the npz schema, the ONNX contract, the metadata, the readers.

``echodrive export`` writes a model folder; the car reads one file from it:

- ``policy.onnx`` (MLP-SARSA): one input ``ranges`` float32 ``[batch, 7]``
  [m], one output ``q_values`` float32 ``[batch, 4]``, the metadata in the
  model-level ``metadata_props`` (each value a JSON string);
- ``qtable.npz`` (Q-learning, SARSA): the members of :data:`NPZ_SCHEMA`, every
  one a plain array (read without pickle), the metadata as one JSON string;
- ``qtable.h``: the table and its shield as C for a microcontroller (never read here);
- ``export_report.json``, or ``export_report.failed.json`` when parity failed.

Both model files carry the same metadata object (:func:`make_metadata`): the
format name and version, the sensor layout they were trained for, the
run's provenance and the policy's safety shield (:data:`SHIELD_KEY`, which
the loaded policy applies). This module states the format and reads it; the writers
live with the exporter (``echodrive.train.model_writers``). It is on the car's
path: numpy and onnxruntime only, never torch, onnx, pygame, gymnasium or numba.
"""

from __future__ import annotations

import enum
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.deploy.discretize import num_states, validate_edges
from echodrive.deploy.recovery_config import RECOVERY_KEY, RecoveryConfig
from echodrive.deploy.shield import (
    NUM_ACTIONS,
    check_distances,
    pack_orders,
    stop_distances,
    valid_orders,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, Action, sensor_layout

ONNX_FILE = "policy.onnx"
NPZ_FILE = "qtable.npz"
HEADER_FILE = "qtable.h"
REPORT_FILE = "export_report.json"
FAILED_REPORT_FILE = "export_report.failed.json"  # written instead when parity fails


class ExportFormat(str, enum.Enum):
    """A file ``echodrive export`` can write (the values are the ``--format`` choices)."""

    ONNX = "onnx"
    NPZ = "npz"
    HEADER = "header"

    def __str__(self) -> str:
        return self.value

    @property
    def file_name(self) -> str:
        """The file's name in a model folder."""
        return {"onnx": ONNX_FILE, "npz": NPZ_FILE, "header": HEADER_FILE}[self.value]


class ModelKind(str, enum.Enum):
    """Which kind of model file a policy was loaded from."""

    ONNX = "onnx"  # policy.onnx, run by onnxruntime
    TABLE = "table"  # qtable.npz, a greedy lookup table

    def __str__(self) -> str:
        return self.value


FORMAT_NAME = "echodrive-policy"
FORMAT_VERSION = 1
#: Metadata keys that say where a model came from (the layout keys are
#: ``echodrive.layout.sensor_layout()``'s).
PROVENANCE_KEYS: tuple[str, ...] = (
    "algorithm",
    "iterations",
    "seed",
    "scenario",
    "scenario_hash",
    "echodrive_version",
)

#: Metadata key of the policy's safety shield (``echodrive.deploy.shield``): a 4 x 7
#: table [m] of the least reading of each sensor that allows each action; the
#: loaded policy applies it.
SHIELD_KEY = "shield_m"
#: The older key: one safety-stop distance [m] (``shield.stop_distances``). A model
#: file with neither key has no shield.
SAFETY_STOP_KEY = "safety_stop_m"

ONNX_INPUT = "ranges"  # float32 [batch, 7], metres
ONNX_OUTPUT = "q_values"  # float32 [batch, 4]
Q_FIXED_MAX = 32767  # largest |q_fixed|; -32768 is never used so the range is symmetric
ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # how an npz (a zip archive) starts
#: How an ONNX file starts: ModelProto's field 1 (ir_version), a varint (protobuf tag 0x08).
ONNX_FIRST_BYTE = b"\x08"


@dataclass(frozen=True)
class NpzMember:
    """The dtype, rank and meaning of one ``qtable.npz`` member."""

    dtype: str  # numpy dtype name; "str" is a unicode string
    ndim: int
    about: str


#: Members of ``qtable.npz``, with E bin edges and S = (E + 1) ** 7 states.
NPZ_SCHEMA: dict[str, NpzMember] = {
    "metadata": NpzMember("str", 0, "the JSON metadata object"),
    "bin_edges_m": NpzMember("float32", 1, "(E,) bin edges [m], ascending"),
    "bin_edges_mm": NpzMember("uint16", 1, "(E,) the same edges as whole millimetres for C"),
    "q_fixed": NpzMember("int16", 2, "(S, 4) Q-values in fixed point, Q = q_fixed * q_scale"),
    "q_scale": NpzMember("float32", 0, "Q-value per least significant bit"),
    "greedy_action": NpzMember("uint8", 1, "(S,) argmax of the float Q-table, lowest id on ties"),
}
NPZ_KEYS: tuple[str, ...] = tuple(NPZ_SCHEMA)
#: Written by this version, optional to read: files of older ones lack it.
NPZ_OPTIONAL: dict[str, NpzMember] = {
    "action_order": NpzMember(
        "uint8", 1, "(S,) each state's actions by falling float Q, 2 bits each (shield.pack_orders)"
    ),
}


@dataclass(frozen=True, eq=False)
class QTable:
    """The contents of ``qtable.npz``, one field per :data:`NPZ_SCHEMA` member."""

    metadata: dict[str, Any]
    bin_edges_m: np.ndarray  # [m] float32 (E,)
    bin_edges_mm: np.ndarray  # [mm] uint16 (E,)
    q_fixed: np.ndarray  # int16 (S, 4)
    q_scale: float  # Q-value per least significant bit of q_fixed
    greedy_action: np.ndarray  # uint8 (S,)
    #: uint8 (S,) packed preference orders; from ``q_fixed`` for a file without them.
    action_order: np.ndarray


def make_metadata(
    *,
    algorithm: str,
    iterations: int,
    seed: int,
    scenario: str,
    scenario_hash: str,
    shield: np.ndarray | None = None,
    recovery: RecoveryConfig | None = None,
) -> dict[str, Any]:
    """The metadata every exported model carries: format, layout, provenance, safety shield,
    and the recovery manoeuvres' settings (``deploy/recovery.py``) where it has them."""
    table = np.zeros((NUM_ACTIONS, NUM_SENSORS), np.float32) if shield is None else shield
    from echodrive import __version__

    extra = {} if recovery is None else {RECOVERY_KEY: recovery.to_json()}
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        **sensor_layout(),
        "algorithm": algorithm,
        "iterations": int(iterations),
        "seed": int(seed),
        "scenario": scenario,
        "scenario_hash": scenario_hash,
        "echodrive_version": __version__,
        SHIELD_KEY: [[float(d) for d in row] for row in check_distances(table, "shield")],
        **extra,
    }


def edges_to_mm(edges_m: np.ndarray) -> np.ndarray:
    """Bin edges [m] float32 -> the equivalent whole-millimetre edges, uint16.

    ``edges_mm[k]`` is the smallest integer ``m`` with
    ``float32(m / 1000) >= edges_m[k]``. Since ``m -> float32(m / 1000)`` is
    non-decreasing, a reading of ``m`` millimetres then lands in exactly the
    bin that the metre rule (:func:`~echodrive.deploy.discretize.state_index`)
    gives ``float32(m / 1000)`` metres, for every ``m``: C on millimetres and
    Python on metres agree by construction, whatever the edges.
    """
    out = np.empty(len(edges_m), dtype=np.uint16)
    for k, edge in enumerate(np.asarray(edges_m, dtype=np.float32)):
        m = max(0, math.ceil(float(edge) * 1000.0))
        while m > 0 and np.float32((m - 1) / 1000.0) >= edge:
            m -= 1
        while np.float32(m / 1000.0) < edge:
            m += 1
        if m > np.iinfo(np.uint16).max:
            raise ConfigError(f"bin edge {float(edge)} m is beyond the uint16 millimetre range")
        out[k] = m
    return out


# -- metadata -------------------------------------------------------------------------


def check_layout(metadata: dict[str, Any], expected: dict[str, Any], path: str | Path) -> None:
    """Raise ModelFormatError naming ``path`` and the field if the layouts differ."""
    for key, want in expected.items():
        if key not in metadata:
            raise ModelFormatError(f"{path}: metadata lacks layout field {key!r}")
        if not _same(metadata[key], want):
            raise ModelFormatError(
                f"{path}: metadata field {key!r} is {metadata[key]!r}, "
                f"but this car's layout has {want!r}"
            )


def _same(a: Any, b: Any) -> bool:
    """Equality for JSON values, with float tolerance for angles and ranges."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def check_metadata(metadata: Any, path: Path, expected: dict[str, Any] | None) -> dict[str, Any]:
    """The metadata if it is ours, of a readable version and for ``expected`` (the car's layout)."""
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT_NAME:
        raise ModelFormatError(f"{path}: no echodrive metadata (format != {FORMAT_NAME!r})")
    version = metadata.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: metadata format_version {version!r} is not supported "
            f"(this echodrive reads 1..{FORMAT_VERSION})"
        )
    check_layout(metadata, sensor_layout() if expected is None else expected, path)
    shield_of(metadata, path)
    return metadata


def shield_of(metadata: dict[str, Any], path: str | Path) -> np.ndarray:
    """The model's safety shield, float32 ``(4, 7)`` [m]: :data:`SHIELD_KEY`, else the
    older :data:`SAFETY_STOP_KEY` as its table, else all zeros (no shield)."""
    if SHIELD_KEY in metadata:
        key, value = SHIELD_KEY, metadata[SHIELD_KEY]
    elif SAFETY_STOP_KEY in metadata:
        key, value = SAFETY_STOP_KEY, metadata[SAFETY_STOP_KEY]
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not ok or not math.isfinite(value) or not 0.0 <= value < RANGE_MAX_M:
            raise ModelFormatError(
                f"{path}: metadata field {key!r} must be metres in [0, {RANGE_MAX_M:g}), "
                f"got {value!r}"
            )
        value = stop_distances(float(value))
    else:
        return np.zeros((NUM_ACTIONS, NUM_SENSORS), np.float32)
    try:
        return check_distances(value, f"metadata field {key!r}")
    except ConfigError as exc:
        raise ModelFormatError(f"{path}: {exc}") from None


# -- policy.onnx ----------------------------------------------------------------------


def read_onnx(path: Path, expected_layout: dict[str, Any] | None) -> tuple[Any, dict[str, Any]]:
    """Open ``policy.onnx`` for one-sample latency; return the session and its checked metadata.

    One intra-op and one inter-op thread, no spinning, sequential execution:
    the car asks for one reading at a time and must not steal the loop's CPU.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    options.log_severity_level = 3  # errors only: a bad file is reported by us
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own classes: InvalidProtobuf, Fail, ...
        reason = str(exc).strip().splitlines()[0][:300]
        raise ModelFormatError(f"{path}: not a loadable ONNX model ({reason})") from None
    _check_io(path, session.get_inputs(), ONNX_INPUT, NUM_SENSORS)
    _check_io(path, session.get_outputs(), ONNX_OUTPUT, len(Action))
    raw = session.get_modelmeta().custom_metadata_map
    metadata: dict[str, Any] = {}
    for key, text in raw.items():
        try:
            metadata[key] = json.loads(text)
        except json.JSONDecodeError:
            raise ModelFormatError(f"{path}: metadata_props {key!r} is not JSON") from None
    return session, check_metadata(metadata, path, expected_layout)


def _check_io(path: Path, args: list, name: str, width: int) -> None:
    """Exactly one float tensor ``name`` of shape ``[batch, width]``."""
    kind = "input" if name == ONNX_INPUT else "output"
    if len(args) != 1 or args[0].name != name:
        got = [a.name for a in args]
        raise ModelFormatError(f"{path}: expected one {kind} named {name!r}, got {got}")
    shape, dtype = list(args[0].shape), args[0].type
    if dtype != "tensor(float)" or len(shape) != 2 or shape[1] != width:
        raise ModelFormatError(
            f"{path}: {kind} {name!r} is {dtype} {shape}, expected tensor(float) [batch, {width}]"
        )


# -- qtable.npz -----------------------------------------------------------------------


def read_table(path: Path, expected_layout: dict[str, Any] | None) -> QTable:
    """Read and check every member of ``qtable.npz`` and its metadata."""
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in NPZ_KEYS if k not in data.files]
            if missing:
                raise ModelFormatError(f"{path}: npz lacks {', '.join(missing)}")
            members = {k: data[k] for k in (*NPZ_KEYS, *NPZ_OPTIONAL) if k in data.files}
    except ModelFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        # ValueError is also numpy refusing an object array (it would need pickle).
        raise ModelFormatError(f"{path}: corrupt or unsafe npz ({exc})") from None
    for key, arr in members.items():
        if not isinstance(arr, np.ndarray):  # numpy returns raw bytes for a non-.npy member
            raise ModelFormatError(f"{path}: member {key!r} is not a plain .npy array")
    check_npz_members(path, members)
    try:
        metadata = json.loads(str(members["metadata"]))
    except json.JSONDecodeError as exc:
        raise ModelFormatError(f"{path}: metadata is not JSON ({exc})") from None
    return QTable(
        metadata=check_metadata(metadata, path, expected_layout),
        bin_edges_m=members["bin_edges_m"],
        bin_edges_mm=members["bin_edges_mm"],
        q_fixed=members["q_fixed"],
        q_scale=float(members["q_scale"]),
        greedy_action=members["greedy_action"],
        action_order=members.get("action_order", orders_from_fixed(members)),
    )


def orders_from_fixed(a: dict[str, np.ndarray]) -> np.ndarray:
    """Packed preference orders of a file without ``action_order``: its greedy action first,
    then the others by falling ``q_fixed`` (lowest id on ties)."""
    q = a["q_fixed"].astype(np.int64)
    rows = np.arange(q.shape[0])
    q[rows, a["greedy_action"].astype(np.int64)] = Q_FIXED_MAX + 1  # the greedy action leads
    return pack_orders(q)


def check_npz_members(path: str | Path, a: dict[str, np.ndarray]) -> None:
    """Dtypes, shapes and value ranges of every member; ModelFormatError names the field."""
    for key, member in NPZ_SCHEMA.items():
        dtype = a[key].dtype
        ok_type = dtype.kind == "U" if member.dtype == "str" else dtype == np.dtype(member.dtype)
        if not ok_type or a[key].ndim != member.ndim:
            raise ModelFormatError(
                f"{path}: field {key!r} is {dtype} with {a[key].ndim} dims, "
                f"expected {member.dtype} with {member.ndim}"
            )
    try:
        validate_edges(a["bin_edges_m"])
    except ConfigError as exc:
        raise ModelFormatError(f"{path}: field 'bin_edges_m': {exc}") from None
    if not np.array_equal(a["bin_edges_mm"], edges_to_mm(a["bin_edges_m"])):
        raise ModelFormatError(f"{path}: field 'bin_edges_mm' does not match 'bin_edges_m'")
    rows = num_states(a["bin_edges_m"])
    if a["q_fixed"].shape != (rows, len(Action)) or a["greedy_action"].shape != (rows,):
        raise ModelFormatError(
            f"{path}: fields 'q_fixed' {a['q_fixed'].shape} and 'greedy_action' "
            f"{a['greedy_action'].shape} do not fit {rows} states x {len(Action)} actions"
        )
    if a["greedy_action"].size and int(a["greedy_action"].max()) >= len(Action):
        raise ModelFormatError(f"{path}: field 'greedy_action' holds an action id >= {len(Action)}")
    if "action_order" in a:
        order = a["action_order"]
        if order.dtype != np.uint8 or order.shape != (rows,):
            raise ModelFormatError(
                f"{path}: field 'action_order' is {order.dtype} {order.shape}, "
                f"expected uint8 ({rows},)"
            )
        if not valid_orders(order):
            raise ModelFormatError(
                f"{path}: field 'action_order' holds a byte that orders the actions with one twice"
            )
        if not np.array_equal(order & 3, a["greedy_action"]):
            raise ModelFormatError(
                f"{path}: field 'action_order' does not start with 'greedy_action'"
            )
    scale = float(a["q_scale"])
    if not math.isfinite(scale) or scale <= 0:
        raise ModelFormatError(f"{path}: field 'q_scale' must be finite and > 0, got {scale}")
