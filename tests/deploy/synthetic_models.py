"""Synthetic model files for the deploy tests: valid files from seeded weights, no training.

The fixtures of tests/deploy/conftest.py are made from these.

The loader and the runtime need files in the exporter's formats, not good
policies; training one through the CLI costs a minute on a loaded two-core
box (tests/train/test_export.py does that). ``synthetic_onnx`` is built by hand
with ``onnx.helper`` (the exporter's graph contract: Sub, Mul, Gemm, Relu,
Gemm), ``synthetic_table`` by the exporter's own table writer. hil_tests'
``onnx_model``/``table_model`` are trained models; these are not.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M
from echodrive.deploy.model_format import make_metadata
from echodrive.layout import NUM_SENSORS, Action
from echodrive.train.model_writers import make_qtable, qtable_npz_bytes

EDGES = np.array(DEFAULT_BIN_EDGES_M, dtype=np.float32)
INPUT_OFFSET_M = 2.0  # [m] the synthetic graph's input offset ...
INPUT_SCALE = 0.5  # [1/m] ... and scale: x = (ranges - 2) * 0.5


def synthetic_metadata(shield: np.ndarray | None = None, **changes) -> dict:
    """The metadata of a synthetic model (a SARSA run that never happened), with ``changes``;
    ``shield`` is its safety shield table (None: no shield, all zeros)."""
    meta = make_metadata(
        algorithm="sarsa",
        iterations=3,
        seed=1,
        scenario="urban",
        scenario_hash="0" * 64,
        shield=shield,
    )
    return {**meta, **changes}


def mlp_weights(seed: int = 0, hidden: int = 32) -> tuple[np.ndarray, ...]:
    """Random (w1, b1, w2, b2) of a 7 -> hidden -> 4 network, float32."""
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(hidden, NUM_SENSORS)).astype(np.float32),
        rng.normal(size=hidden).astype(np.float32),
        rng.normal(size=(len(Action), hidden)).astype(np.float32),
        rng.normal(size=len(Action)).astype(np.float32),
    )


def reference_q(weights, ranges: np.ndarray) -> np.ndarray:
    """The synthetic graph's Q-values in float64 numpy."""
    w1, b1, w2, b2 = (w.astype(np.float64) for w in weights)
    x = (np.asarray(ranges, dtype=np.float64) - INPUT_OFFSET_M) * INPUT_SCALE
    return np.maximum(x @ w1.T + b1, 0.0) @ w2.T + b2


def write_synthetic_onnx(
    path: Path, weights, *, metadata: dict | None, width: int = NUM_SENSORS
) -> Path:
    """An ONNX MLP with ``weights`` at ``path``; ``width`` != 7 gives a wrong input shape."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    w1, b1, w2, b2 = weights
    inits = [
        numpy_helper.from_array(np.full(width, INPUT_OFFSET_M, np.float32), "offset"),
        numpy_helper.from_array(np.full(width, INPUT_SCALE, np.float32), "scale"),
        numpy_helper.from_array(w1[:, :width].copy(), "w1"),
        numpy_helper.from_array(b1, "b1"),
        numpy_helper.from_array(w2, "w2"),
        numpy_helper.from_array(b2, "b2"),
    ]
    nodes = [
        helper.make_node("Sub", ["ranges", "offset"], ["c"]),
        helper.make_node("Mul", ["c", "scale"], ["x"]),
        helper.make_node("Gemm", ["x", "w1", "b1"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], ["hr"]),
        helper.make_node("Gemm", ["hr", "w2", "b2"], ["q_values"], transB=1),
    ]
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("ranges", TensorProto.FLOAT, ["batch", width])],
        [helper.make_tensor_value_info("q_values", TensorProto.FLOAT, ["batch", len(Action)])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    for key, value in (metadata or {}).items():
        model.metadata_props.add(key=key, value=json.dumps(value))
    onnx.checker.check_model(model, full_check=True)
    path.write_bytes(model.SerializeToString())
    return path


def write_synthetic_table(path: Path, q_table: np.ndarray, metadata: dict | None = None) -> Path:
    """``q_table`` on the default bin edges as a ``qtable.npz``, by the exporter's writer."""
    table = make_qtable(q_table, EDGES, metadata or synthetic_metadata())
    path.write_bytes(qtable_npz_bytes(table))
    return path
