"""Torch-free policy loading for the car: ONNX MLPs and fixed-point Q-tables.

``load_policy(path)`` reads either model file that ``echodrive export`` writes
(the format is :mod:`echodrive.deploy.model_format`) and returns a
:class:`Policy` that maps seven ranges [m] to an
:class:`~echodrive.layout.Action`:

- ``policy.onnx`` (MLP-SARSA): run by onnxruntime on one CPU thread, with
  pre-bound buffers so one reading costs no allocation.
- ``qtable.npz`` (Q-learning, SARSA): the greedy action table computed from
  the float Q-table, int16 fixed-point Q-values with their scale, bin edges.

Both carry the sensor layout they were trained for; it is checked against the
car's (``echodrive.layout.sensor_layout()`` by default) so a model trained for
another sensor ring fails at load time, not on the road. This module must
never import torch, pygame, gymnasium or numba: it runs on the Raspberry Pi.

``act`` and ``act_batch`` apply the model's safety shield (its metadata's
table, :mod:`echodrive.deploy.shield`): the action is the one of highest Q
among those the shield allows on the reading; STOP is always allowed.
``q_values`` stay the network's or table's own values.

Inputs are clipped into the model's ``[range_min_m, range_max_m]``, the
HC-SR04's domain the policy was trained on; NaN ranges raise ``ValueError``
(a broken sensor driver must not silently read as "far" or "near").
Greedy ties go to the lowest action id (``np.argmax`` order), as in training.
"""

from __future__ import annotations

import abc
import bisect
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.deploy.discretize import state_index
from echodrive.deploy.model_format import (
    ONNX_FIRST_BYTE,
    ONNX_INPUT,
    ONNX_OUTPUT,
    ZIP_MAGIC,
    ModelKind,
    QTable,
    read_onnx,
    read_table,
    shield_of,
)
from echodrive.deploy.recovery_config import recovery_of
from echodrive.deploy.shield import (
    allowed_actions,
    allowed_one,
    first_allowed,
    shielded_greedy,
    unpack_orders,
)
from echodrive.errors import ModelFormatError
from echodrive.layout import NUM_SENSORS, Action

__all__ = ["OnnxPolicy", "Policy", "TablePolicy", "load_policy"]

_ACTIONS: tuple[Action, ...] = tuple(Action)


class Policy(abc.ABC):
    """A loaded policy: seven ranges [m] -> greedy Action, and its Q-values.

    One instance is not thread-safe (``act`` reuses pre-allocated buffers);
    give each thread its own. ``close()`` is idempotent; a policy is also a
    context manager.
    """

    kind: ModelKind

    def __init__(self, path: Path, metadata: dict[str, Any]) -> None:
        self.path = path
        self.metadata = metadata
        self.closed = False
        self.range_min_m = float(metadata["range_min_m"])  # [m]
        self.range_max_m = float(metadata["range_max_m"])  # [m]
        self.shield = shield_of(metadata, path)  # float32 (4, 7) [m]; zeros: off
        #: The recovery manoeuvres' settings the model brings; None: exported without them.
        self.recovery = recovery_of(metadata, path)
        # The shield reads clipped ranges, and no clipped range is below range_min_m,
        # so a table entry at or under it never blocks: the shield is then off.
        self._shield_on = bool((self.shield > np.float32(self.range_min_m)).any())
        self._rows = self.shield.tolist()  # float32 values as Python floats, for act()

    def act(self, ranges) -> Action:
        """Greedy action for one ``(7,)`` reading [m] among those the shield allows."""
        return _ACTIONS[self.act_batch(np.asarray(ranges).reshape(1, NUM_SENSORS))[0]]

    def act_batch(self, ranges) -> np.ndarray:
        """Greedy actions for ``(N, 7)`` readings [m] -> int64 ``(N,)``, among those the
        shield allows."""
        r = self._batch(ranges)
        return self._shielded_batch(r, allowed_actions(r, self.shield))

    def allowed(self, ranges) -> list[bool]:
        """Which of the four actions the shield allows on one ``(7,)`` reading [m]."""
        return allowed_one(self._clip_one(ranges), self._rows)

    def _clip_one(self, ranges) -> list[float]:
        values = np.asarray(ranges, dtype=np.float32).tolist()
        if len(values) != NUM_SENSORS:
            raise ValueError(f"expected {NUM_SENSORS} ranges, got {len(values)}")
        lo, hi = float(np.float32(self.range_min_m)), float(np.float32(self.range_max_m))
        return [lo if v < lo else hi if v > hi else v for v in values]

    @abc.abstractmethod
    def _shielded_batch(self, ranges: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        """int64 ``(N,)``: the best of ``allowed`` ``(N, 4)`` for checked ``(N, 7)`` readings."""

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

    kind = ModelKind.ONNX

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
        q = self._run_one(ranges)
        if self._shield_on:
            allowed = allowed_one(self._x.tolist(), self._rows)  # on the clipped copy
            if not all(allowed):
                best = max((a for a in range(len(_ACTIONS)) if allowed[a]), key=lambda a: q[a])
                return _ACTIONS[best]
        return _ACTIONS[int(q.argmax())]

    def q_values(self, ranges) -> np.ndarray:
        return self._run_one(ranges).copy()

    def q_values_batch(self, ranges) -> np.ndarray:
        if self._session is None:
            raise RuntimeError(f"{self.path}: policy is closed")
        return self._session.run(self._names, {ONNX_INPUT: self._batch(ranges)})[0]

    def _shielded_batch(self, ranges: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        return shielded_greedy(self.q_values_batch(ranges), allowed)

    def close(self) -> None:
        super().close()
        self._session = None
        self._binding = None


class TablePolicy(Policy):
    """A tabular policy (``qtable.npz``): bin the seven ranges, look up the greedy action."""

    kind = ModelKind.TABLE

    def __init__(self, path: Path, table: QTable) -> None:
        super().__init__(path, table.metadata)
        self.bin_edges_m = table.bin_edges_m
        self.bin_edges_mm = table.bin_edges_mm
        self.greedy_action = table.greedy_action
        self.q_fixed = table.q_fixed
        self.q_scale = table.q_scale
        # act()'s pure-Python path: float32 values compared as Python floats
        # give exactly np.searchsorted's float32 comparisons.
        self._edges = [float(e) for e in self.bin_edges_m]
        base = len(self._edges) + 1
        self._weights = [base**i for i in range(NUM_SENSORS)]
        self._greedy = [_ACTIONS[a] for a in self.greedy_action.tolist()]
        self.action_order = unpack_orders(table.action_order)  # int64 (S, 4)
        self._orders = self.action_order.tolist()
        self._lo = float(np.float32(self.range_min_m))
        self._hi = float(np.float32(self.range_max_m))

    def state_of(self, ranges) -> int:
        """Table row of one ``(7,)`` reading [m]: same as ``discretize.state_index``."""
        return self._state_of(np.asarray(ranges, dtype=np.float32).tolist())

    def _state_of(self, values: list[float]) -> int:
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
        values = np.asarray(ranges, dtype=np.float32).tolist()
        state = self._state_of(values)  # raises on NaN or a wrong length
        if self._shield_on:
            allowed = allowed_one(self._clip_one(values), self._rows)
            if not all(allowed):
                return _ACTIONS[next(a for a in self._orders[state] if allowed[a])]
        return self._greedy[state]

    def _shielded_batch(self, ranges: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        orders = self.action_order[state_index(ranges, self.bin_edges_m)]
        return first_allowed(orders, allowed)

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
    if head in ZIP_MAGIC:
        return TablePolicy(path, read_table(path, expected_layout))
    if path.suffix == ".npz":
        raise ModelFormatError(f"{path}: not an npz file (no zip header)")
    if path.suffix != ".onnx" and head[:1] != ONNX_FIRST_BYTE:
        raise ModelFormatError(
            f"{path}: not a model file; expected policy.onnx (MLP-SARSA) or qtable.npz "
            "(Q-learning, SARSA) as written by `echodrive export`"
        )
    session, metadata = read_onnx(path, expected_layout)
    return OnnxPolicy(path, session, metadata)
