"""Torch-free policy loading for the car: ONNX MLPs and fixed-point Q-tables.

``load_policy(path)`` reads either file that ``echodrive export`` writes and
returns a :class:`Policy` that maps seven ranges [m] to an
:class:`~echodrive.layout.Action`:

- ``policy.onnx`` (MLP-SARSA): run by onnxruntime, set up for one-sample
  latency (one intra-op and one inter-op thread, no spinning, sequential).
- ``qtable.npz`` (Q-learning, SARSA): the greedy action table computed from
  the float Q-table, int16 fixed-point Q-values with their scale, bin edges.

Both carry the sensor layout they were trained for; it is checked against the
car's (``echodrive.layout.sensor_layout()`` by default) so a model trained for
another sensor ring fails at load time, not on the road. This module must
never import torch, pygame, gymnasium or numba: it runs on the Raspberry Pi.

Inputs are clipped into the model's ``[range_min_m, range_max_m]``, the
HC-SR04's domain the policy was trained on; NaN ranges raise ``ValueError``
(a broken sensor driver must not silently read as "far" or "near").
Greedy ties go to the lowest action id (``np.argmax`` order), as in training.
"""

from __future__ import annotations

import abc
import bisect
import io
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.deploy.discretize import num_states, state_index, validate_edges
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, Action, sensor_layout

FORMAT_NAME = "echodrive-policy"
FORMAT_VERSION = 1
ONNX_INPUT = "ranges"  # float32 [batch, 7], metres
ONNX_OUTPUT = "q_values"  # float32 [batch, 4]
#: Members of ``qtable.npz``; every one is a plain array (no pickle needed).
NPZ_KEYS: dict[str, str] = {
    "metadata": "0-d unicode string: the JSON metadata object",
    "bin_edges_m": "float32 (E,): bin edges [m], ascending",
    "bin_edges_mm": "uint16 (E,): the same edges as whole millimetres for C (see cheader.py)",
    "q_fixed": "int16 (S, 4): Q-values in fixed point, Q = q_fixed * q_scale",
    "q_scale": "float32 (): Q-value per least significant bit",
    "greedy_action": "uint8 (S,): argmax of the float Q-table, lowest id on ties",
}
Q_FIXED_MAX = 32767  # largest |q_fixed|; -32768 is never used so the range is symmetric
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_ACTIONS: tuple[Action, ...] = tuple(Action)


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


def make_metadata(
    *, algorithm: str, iterations: int, seed: int, scenario: str, scenario_hash: str
) -> dict[str, Any]:
    """The metadata every exported policy carries: layout, actions and provenance."""
    from echodrive import __version__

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
    }


def quantize_q(q_table: np.ndarray) -> tuple[np.ndarray, float]:
    """Float Q-table -> (int16 ``q_fixed``, ``q_scale``) with ``|Q - q_fixed * q_scale| <= q_scale / 2``.

    The scale maps the largest ``|Q|`` to ``Q_FIXED_MAX``; Q-values closer than
    one step can tie or swap after rounding, which is why the greedy table is
    taken from the float table, not from these.
    """
    q = np.asarray(q_table, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise ConfigError("Q-table contains NaN or infinite values")
    peak = float(np.abs(q).max()) if q.size else 0.0
    scale = float(np.float32(peak / Q_FIXED_MAX)) if peak > 0 else 1.0
    # float32 rounding of the scale may push peak / scale a hair past the limit.
    fixed = np.clip(np.rint(q / scale), -Q_FIXED_MAX, Q_FIXED_MAX).astype(np.int16)
    return fixed, scale


def table_arrays(q_table: np.ndarray, bin_edges_m, metadata: dict[str, Any]) -> dict:
    """The members of ``qtable.npz`` for a float Q-table ``(S, 4)`` and its bin edges [m]."""
    edges = validate_edges(bin_edges_m)
    q = np.asarray(q_table, dtype=np.float64)
    if q.shape != (num_states(edges), len(Action)):
        raise ConfigError(f"Q-table shape {q.shape} does not fit {len(edges)} bin edges")
    fixed, scale = quantize_q(q)
    return {
        "metadata": np.array(json.dumps(metadata, sort_keys=True)),
        "bin_edges_m": edges,
        "bin_edges_mm": edges_to_mm(edges),
        "q_fixed": fixed,
        "q_scale": np.array(scale, dtype=np.float32),
        "greedy_action": q.argmax(axis=1).astype(np.uint8),  # lowest id wins ties
    }


def table_npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """Serialise :func:`table_arrays` as an uncompressed npz (the exporter writes it atomically)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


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


def _check_metadata(metadata: Any, path: Path, expected: dict[str, Any] | None) -> dict:
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT_NAME:
        raise ModelFormatError(f"{path}: no echodrive metadata (format != {FORMAT_NAME!r})")
    version = metadata.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: metadata format_version {version!r} is not supported "
            f"(this echodrive reads 1..{FORMAT_VERSION})"
        )
    check_layout(metadata, sensor_layout() if expected is None else expected, path)
    return metadata


class Policy(abc.ABC):
    """A loaded policy: seven ranges [m] -> greedy Action, and its Q-values.

    One instance is not thread-safe (``act`` reuses pre-allocated buffers);
    give each thread its own. ``close()`` is idempotent; a policy is also a
    context manager.
    """

    kind: str = ""

    def __init__(self, path: Path, metadata: dict[str, Any]) -> None:
        self.path = path
        self.metadata = metadata
        self.closed = False
        self.range_min_m = float(metadata["range_min_m"])  # [m]
        self.range_max_m = float(metadata["range_max_m"])  # [m]

    def act(self, ranges) -> Action:
        """Greedy action for one ``(7,)`` reading [m]."""
        return _ACTIONS[self.act_batch(np.asarray(ranges).reshape(1, NUM_SENSORS))[0]]

    @abc.abstractmethod
    def act_batch(self, ranges) -> np.ndarray:
        """Greedy actions for ``(N, 7)`` readings [m] -> int64 ``(N,)``."""

    def q_values(self, ranges) -> np.ndarray:
        """Q-values float32 ``(4,)`` of one ``(7,)`` reading [m]."""
        return self.q_values_batch(_single(ranges))[0]

    @abc.abstractmethod
    def q_values_batch(self, ranges) -> np.ndarray:
        """Q-values float32 ``(N, 4)`` of ``(N, 7)`` readings [m]."""

    def close(self) -> None:
        """Release the model; safe to call twice."""
        self.closed = True

    def __enter__(self) -> Policy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _batch(self, ranges) -> np.ndarray:
        """Validate ``(N, 7)`` readings; return them clipped, float32, C-contiguous."""
        r = np.array(ranges, dtype=np.float32, order="C", ndmin=2)
        if r.ndim != 2 or r.shape[1] != NUM_SENSORS:
            raise ValueError(f"expected ranges of shape (N, {NUM_SENSORS}), got {r.shape}")
        if np.isnan(r).any():
            raise ValueError("ranges contain NaN")
        return np.clip(r, self.range_min_m, self.range_max_m, out=r)


def _single(ranges) -> np.ndarray:
    r = np.asarray(ranges, dtype=np.float32)
    if r.shape != (NUM_SENSORS,):
        raise ValueError(f"expected ranges of shape ({NUM_SENSORS},), got {r.shape}")
    return r.reshape(1, NUM_SENSORS)


class OnnxPolicy(Policy):
    """An MLP exported to ONNX (``policy.onnx``), run by onnxruntime on one CPU thread."""

    kind = "onnx"

    def __init__(self, path: Path, session: Any, metadata: dict[str, Any]) -> None:
        super().__init__(path, metadata)
        import onnxruntime as ort

        self._session = session
        # act() binds these buffers once: a call copies 7 floats in, runs the
        # graph and reads 4 floats out, with no per-call dict or array allocation.
        self._in = np.zeros((1, NUM_SENSORS), dtype=np.float32)
        self._out = np.zeros((1, len(Action)), dtype=np.float32)
        self._x, self._q = self._in[0], self._out[0]  # 1-D views, made once
        self._lo = np.full(NUM_SENSORS, self.range_min_m, dtype=np.float32)
        self._hi = np.full(NUM_SENSORS, self.range_max_m, dtype=np.float32)
        self._ones = np.ones(NUM_SENSORS, dtype=np.float32)
        self._binding = session.io_binding()
        self._binding.bind_cpu_input(ONNX_INPUT, self._in)
        self._out_value = ort.OrtValue.ortvalue_from_numpy(self._out)
        self._binding.bind_ortvalue_output(ONNX_OUTPUT, self._out_value)
        self._names = [ONNX_OUTPUT]

    @property
    def session(self) -> Any:
        """The onnxruntime ``InferenceSession`` (None once closed)."""
        return self._session

    def _run_one(self, ranges) -> np.ndarray:
        if len(ranges) != NUM_SENSORS:  # a length-1 reading would broadcast silently
            raise ValueError(f"expected {NUM_SENSORS} ranges, got {len(ranges)}")
        if self._session is None:
            raise RuntimeError(f"{self.path}: policy is closed")
        x = self._x
        np.maximum(ranges, self._lo, out=x)  # copies in; maximum and minimum keep NaN ...
        np.minimum(x, self._hi, out=x)
        total = x.dot(self._ones)  # ... so a NaN reading makes this NaN (1 us, vs 3 for isnan)
        if total != total:
            raise ValueError("ranges contain NaN")
        self._session.run_with_iobinding(self._binding)
        return self._q

    def act(self, ranges) -> Action:
        return _ACTIONS[int(self._run_one(ranges).argmax())]

    def q_values(self, ranges) -> np.ndarray:
        return self._run_one(ranges).copy()

    def q_values_batch(self, ranges) -> np.ndarray:
        if self._session is None:
            raise RuntimeError(f"{self.path}: policy is closed")
        return self._session.run(self._names, {ONNX_INPUT: self._batch(ranges)})[0]

    def act_batch(self, ranges) -> np.ndarray:
        return self.q_values_batch(ranges).argmax(axis=1).astype(np.int64)

    def close(self) -> None:
        super().close()
        self._session = None
        self._binding = None


class TablePolicy(Policy):
    """A tabular policy (``qtable.npz``): bin the seven ranges, look up the greedy action."""

    kind = "table"

    def __init__(self, path: Path, arrays: dict[str, np.ndarray], metadata: dict) -> None:
        super().__init__(path, metadata)
        self.bin_edges_m = arrays["bin_edges_m"]
        self.bin_edges_mm = arrays["bin_edges_mm"]
        self.greedy_action = arrays["greedy_action"]
        self.q_fixed = arrays["q_fixed"]
        self.q_scale = float(arrays["q_scale"])
        # act()'s pure-Python path: float32 values compared as Python floats
        # give exactly np.searchsorted's float32 comparisons.
        self._edges = [float(e) for e in self.bin_edges_m]
        base = len(self._edges) + 1
        self._weights = [base**i for i in range(NUM_SENSORS)]
        self._greedy = [_ACTIONS[a] for a in self.greedy_action.tolist()]
        self._lo = float(np.float32(self.range_min_m))
        self._hi = float(np.float32(self.range_max_m))

    def state_of(self, ranges) -> int:
        """Table row of one ``(7,)`` reading [m]: same as ``discretize.state_index``."""
        values = np.asarray(ranges, dtype=np.float32).tolist()
        if len(values) != NUM_SENSORS:
            raise ValueError(f"expected {NUM_SENSORS} ranges, got {len(values)}")
        index = 0
        lo, hi = self._lo, self._hi
        for v, w in zip(values, self._weights, strict=True):
            if v != v:
                raise ValueError("ranges contain NaN")
            clipped = lo if v < lo else hi if v > hi else v  # as Policy._batch clips
            index += bisect.bisect_right(self._edges, clipped) * w
        return index

    def act(self, ranges) -> Action:
        return self._greedy[self.state_of(ranges)]

    def act_batch(self, ranges) -> np.ndarray:
        return self.greedy_action[state_index(self._batch(ranges), self.bin_edges_m)].astype(
            np.int64
        )

    def q_values_batch(self, ranges) -> np.ndarray:
        """Dequantised Q-values ``q_fixed * q_scale`` (within half a step of the float table)."""
        rows = self.q_fixed[state_index(self._batch(ranges), self.bin_edges_m)]
        return (rows.astype(np.float32) * np.float32(self.q_scale)).astype(np.float32)


def load_policy(path: str | Path, *, expected_layout: dict | None = None) -> Policy:
    """Load ``policy.onnx`` or ``qtable.npz`` (told apart by content, not name).

    Args:
        path: the exported file.
        expected_layout: the car's sensor layout; ``sensor_layout()`` if None.

    Raises:
        ModelFormatError: naming the file and the problem, if it is missing,
            corrupt, of the wrong shape, without metadata, or for another layout.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as exc:
        raise ModelFormatError(f"{path}: cannot read policy file ({exc.strerror})") from None
    if head in _ZIP_MAGIC:
        arrays, metadata = _read_table(path)
        return TablePolicy(path, arrays, _check_metadata(metadata, path, expected_layout))
    if path.suffix == ".npz":
        raise ModelFormatError(f"{path}: not an npz file (no zip header)")
    session, metadata = _open_onnx(path)
    return OnnxPolicy(path, session, _check_metadata(metadata, path, expected_layout))


def _open_onnx(path: Path) -> tuple[Any, dict[str, Any]]:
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
    return session, metadata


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


def _read_table(path: Path) -> tuple[dict[str, np.ndarray], Any]:
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in NPZ_KEYS if k not in data.files]
            if missing:
                raise ModelFormatError(f"{path}: npz lacks {', '.join(missing)}")
            arrays = {k: data[k] for k in NPZ_KEYS}
    except ModelFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        # ValueError is also numpy refusing an object array (it would need pickle).
        raise ModelFormatError(f"{path}: corrupt or unsafe npz ({exc})") from None
    for key, arr in arrays.items():
        if not isinstance(arr, np.ndarray):  # numpy returns raw bytes for a non-.npy member
            raise ModelFormatError(f"{path}: member {key!r} is not a plain .npy array")
    _check_table_arrays(path, arrays)
    try:
        metadata = json.loads(str(arrays["metadata"]))
    except json.JSONDecodeError as exc:
        raise ModelFormatError(f"{path}: metadata is not JSON ({exc})") from None
    return arrays, metadata


def _check_table_arrays(path: Path, a: dict[str, np.ndarray]) -> None:
    """Dtypes, shapes and value ranges of every member; ModelFormatError names the field."""
    expect = {
        "metadata": ("U", 0),
        "bin_edges_m": (np.float32, 1),
        "bin_edges_mm": (np.uint16, 1),
        "q_fixed": (np.int16, 2),
        "q_scale": (np.float32, 0),
        "greedy_action": (np.uint8, 1),
    }
    for key, (dtype, ndim) in expect.items():
        ok_type = a[key].dtype.kind == "U" if dtype == "U" else a[key].dtype == dtype
        if not ok_type or a[key].ndim != ndim:
            raise ModelFormatError(
                f"{path}: field {key!r} is {a[key].dtype} with {a[key].ndim} dims, "
                f"expected {np.dtype(dtype).name if dtype != 'U' else 'str'} with {ndim}"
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
    scale = float(a["q_scale"])
    if not math.isfinite(scale) or scale <= 0:
        raise ModelFormatError(f"{path}: field 'q_scale' must be finite and > 0, got {scale}")
