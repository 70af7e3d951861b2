"""The writers of the model files: a float Q-table -> ``qtable.npz``, a Q-network -> ONNX.

They serve only ``echodrive export`` (:mod:`echodrive.train.export`), which
checks what they write with the car's own loader; the format itself (names,
npz schema, ONNX contract, metadata) is :mod:`echodrive.deploy.model_format`.
The table writers need numpy only; torch and onnx are imported inside the
ONNX writer.

The ONNX exporter is ``torch.onnx.export(dynamo=True)``: the TorchScript
exporter (``dynamo=False``) is deprecated since torch 2.9 and slated for
removal, and for this network both emit the same nodes. The network is
exported with its scaling folded into the two layers (Gemm, Relu, Gemm; see
:func:`fold_scaling`). Opset 18 and IR version 10 load in onnxruntime >= 1.18, the floor of the car's
range in pyproject.toml (``.ci/arm64_check.sh`` drives such a model with it).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from collections import OrderedDict
from typing import Any

import numpy as np

from echodrive.deploy.discretize import num_states, validate_edges
from echodrive.deploy.model_format import (
    NPZ_FILE,
    NPZ_OPTIONAL,
    NPZ_SCHEMA,
    ONNX_INPUT,
    ONNX_OUTPUT,
    Q_FIXED_MAX,
    QTable,
    check_npz_members,
    edges_to_mm,
)
from echodrive.deploy.shield import pack_orders
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, Action

OPSET = 18  # Gemm and Relu at opset 18 run in any onnxruntime >= 1.14; the car needs <= 20
IR_VERSION = 10  # ONNX 1.16+; onnxruntime loads IR 10 since 1.18 (ONNX 1.16)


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


def make_qtable(q_table: np.ndarray, bin_edges_m, metadata: dict[str, Any]) -> QTable:
    """The contents of ``qtable.npz`` for a float Q-table ``(S, 4)`` and its bin edges [m]."""
    edges = validate_edges(bin_edges_m)
    q = np.asarray(q_table, dtype=np.float64)
    if q.shape != (num_states(edges), len(Action)):
        raise ConfigError(f"Q-table shape {q.shape} does not fit {len(edges)} bin edges")
    fixed, scale = quantize_q(q)
    return QTable(
        metadata=metadata,
        bin_edges_m=edges,
        bin_edges_mm=edges_to_mm(edges),
        q_fixed=fixed,
        q_scale=scale,
        greedy_action=q.argmax(axis=1).astype(np.uint8),  # lowest id wins ties
        action_order=pack_orders(q),  # from the float table: no fixed-point rounding
    )


def npz_members(table: QTable) -> dict[str, np.ndarray]:
    """The arrays stored in ``qtable.npz``, with the dtypes of ``NPZ_SCHEMA``."""
    values = {
        "metadata": json.dumps(table.metadata, sort_keys=True),
        "bin_edges_m": table.bin_edges_m,
        "bin_edges_mm": table.bin_edges_mm,
        "q_fixed": table.q_fixed,
        "q_scale": table.q_scale,
        "greedy_action": table.greedy_action,
        "action_order": table.action_order,
    }
    return {
        name: np.asarray(values[name], dtype=None if member.dtype == "str" else member.dtype)
        for name, member in {**NPZ_SCHEMA, **NPZ_OPTIONAL}.items()
    }


def qtable_npz_bytes(table: QTable) -> bytes:
    """Serialise ``table`` as an uncompressed npz (the exporter writes it atomically).

    The members are first held to the schema the car's loader enforces, so a
    writer bug fails here, naming the member, not on the car.
    """
    members = npz_members(table)
    check_npz_members(NPZ_FILE, members)
    buf = io.BytesIO()
    np.savez(buf, **members)
    return buf.getvalue()


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's progress chatter (pass logs, torchvision and deprecation notes)."""
    names = ("torch.onnx", "torch.export", "onnx_ir", "onnxscript")
    saved = [(logging.getLogger(n), logging.getLogger(n).level) for n in names]
    try:
        for logger, _ in saved:
            logger.setLevel(logging.ERROR)
        with warnings.catch_warnings(), contextlib.redirect_stdout(None):
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        for logger, level in saved:
            logger.setLevel(level)


def fold_scaling(net: Any) -> Any:
    """``net`` as Linear -> ReLU -> Linear with its input and output scaling folded in.

    ``((r - offset) * scale) @ W1.T + b1`` is ``r @ (W1 * scale).T + (b1 - W1 @ (scale *
    offset))`` and ``y * k`` is ``h @ (k W2).T + k b2``, computed in float64 and
    rounded once. The graph then has three nodes instead of six, which takes
    ~2.5 us (a fifth) off every one-reading onnxruntime call; the scaling still
    lives inside the graph, and parity is measured against the unfolded ``net``.
    """
    import torch
    from torch import nn

    children = sorted(name for name, _ in net.named_children())
    if children != ["hidden", "out"] or not isinstance(net.hidden, nn.Linear):
        raise ModelFormatError(
            f"fold_scaling knows QNetwork as hidden -> ReLU -> out, got layers {children}"
        )
    with torch.no_grad():
        w1, b1 = net.hidden.weight.double(), net.hidden.bias.double()
        w2, b2 = net.out.weight.double(), net.out.bias.double()
        offset, scale = net.input_offset.double(), net.input_scale.double()
        k = net.output_scale.double() if hasattr(net, "output_scale") else torch.tensor(1.0)
        hidden = nn.Linear(w1.shape[1], w1.shape[0])
        out = nn.Linear(w2.shape[1], w2.shape[0])
        hidden.weight.copy_(w1 * scale)
        hidden.bias.copy_(b1 - w1 @ (scale * offset))
        out.weight.copy_(w2 * k)
        out.bias.copy_(b2 * k)
    layers = OrderedDict(hidden=hidden, relu=nn.ReLU(), out=out)  # initialiser names in the graph
    return nn.Sequential(layers).eval()


def onnx_model_bytes(net: Any, metadata: dict[str, Any]) -> bytes:
    """Export ``net`` (folded, see :func:`fold_scaling`) with the dynamo exporter, add
    metadata, check it fully; return the bytes."""
    import onnx
    import torch

    sample = torch.rand(2, NUM_SENSORS) * RANGE_MAX_M  # batch 2: torch.export specialises 0 and 1
    with _quiet_exporter():
        program = torch.onnx.export(
            fold_scaling(net),
            (sample,),
            dynamo=True,
            opset_version=OPSET,
            input_names=[ONNX_INPUT],
            output_names=[ONNX_OUTPUT],
            dynamic_shapes=({0: torch.export.Dim("batch")},),  # by position: one input
            verbose=False,
        )
    model = program.model_proto
    model.ir_version = min(model.ir_version, IR_VERSION)
    model.doc_string = "echodrive policy: ranges [m] (batch, 7) -> q_values (batch, 4)"
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=json.dumps(value))
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()
