"""``echodrive export``: a trained run -> files the car (or a microcontroller) can run.

- MLP-SARSA -> ``policy.onnx``: input ``ranges`` float32 ``[batch, 7]`` [m],
  output ``q_values`` float32 ``[batch, 4]``, input scaling inside the graph,
  metadata in model-level ``metadata_props`` (each value a JSON string).
- Q-learning / SARSA -> ``qtable.npz`` (see ``deploy.policy.NPZ_KEYS``) and
  ``qtable.h`` (see ``deploy.cheader``).

Every export measures parity on ``parity_count`` states (half from simulator
rollouts with random actions, half uniform in ``[RANGE_MIN_M, RANGE_MAX_M]``)
by loading the written bytes with the car's own loader, and records it in
``export_report.json``. Files are built in a hidden staging folder inside the
output folder and renamed into place only when every check has passed, so a
failed export leaves no policy file behind, only ``export_report.failed.json``
saying why (a previous export's files and report in the folder stay as they were).

The ONNX exporter is ``torch.onnx.export(dynamo=True)``: the TorchScript
exporter (``dynamo=False``) is deprecated since torch 2.9 and slated for
removal, and for this network both emit the same nodes. The network is
exported with its scaling folded into the two layers (Gemm, Relu, Gemm; see
``fold_scaling``). Opset 18 and IR version 10 load in onnxruntime >= 1.22.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.atomic import atomic_write_bytes, write_json_atomic
from echodrive.deploy import cheader
from echodrive.deploy.discretize import state_index
from echodrive.deploy.policy import (
    ONNX_INPUT,
    ONNX_OUTPUT,
    Policy,
    TablePolicy,
    load_policy,
    make_metadata,
    table_arrays,
    table_npz_bytes,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M
from echodrive.train.checkpoint import RunArtifacts, load_run, read_config
from echodrive.train.config import TABULAR_ALGOS

log = logging.getLogger(__name__)

ONNX_FILE = "policy.onnx"
NPZ_FILE = "qtable.npz"
HEADER_FILE = "qtable.h"
REPORT_FILE = "export_report.json"
FAILED_REPORT_FILE = "export_report.failed.json"  # written instead when parity fails
REPORT_FORMAT = "echodrive-export-report"
FORMATS: tuple[str, ...] = ("onnx", "npz", "header")
FORMAT_FILES = {"onnx": ONNX_FILE, "npz": NPZ_FILE, "header": HEADER_FILE}
OPSET = 18  # <= 20 (issue 4); Gemm and Relu at opset 18 run in any onnxruntime >= 1.14
IR_VERSION = 10  # ONNX 1.16+; onnxruntime loads IR 10 since 1.20, so 1.22 does
MAX_ABS_DQ = 1e-5  # issue 4: max |Q_onnx - Q_torch|, here per unit of max |Q| (onnx_parity)
PARITY_STATES = 100_000  # issue 4: at least this many states per parity check
SINGLE_SAMPLE_STATES = 2_000  # states also run one by one through Policy.act()
_CHUNK = 16_384  # states per batched forward pass
ROLLOUT_ENVS = 200  # parallel rollouts for the simulator half of the states


@dataclass(frozen=True)
class ParityStates:
    """States [m] float32 ``(n, 7)`` from simulator rollouts and uniform in range."""

    rollout: np.ndarray
    uniform: np.ndarray

    @property
    def all(self) -> np.ndarray:
        return np.concatenate([self.rollout, self.uniform])


def parity_states(scenario: str, count: int, seed: int) -> ParityStates:
    """``count`` states: ``count // 2`` observed in rollouts of ``scenario``, the rest uniform."""
    from echodrive.sim import UrbanVectorEnv
    from echodrive.sim.baselines import POLICIES

    if count < 2:
        raise ConfigError(f"parity needs at least 2 states, got {count}")
    rng = np.random.default_rng(seed)
    n_roll = count // 2
    env = UrbanVectorEnv(ROLLOUT_ENVS, scenario, autoreset_mode="same_step")
    try:
        obs, _ = env.reset(seed=seed)
        chunks, have = [obs], len(obs)
        while have < n_roll:
            obs, *_ = env.step(POLICIES["random"](obs, rng))
            chunks.append(obs)
            have += len(obs)
    finally:
        env.close()
    rollout = np.concatenate(chunks)[:n_roll].astype(np.float32)
    uniform = rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (count - n_roll, NUM_SENSORS))
    return ParityStates(rollout, uniform.astype(np.float32))


def _torch_q(net: Any, states: np.ndarray, *, double: bool = False) -> np.ndarray:
    """Q-values of ``net`` in float32 as trained, or in float64 as the exact reference."""
    import copy

    import torch

    model = copy.deepcopy(net).double() if double else net
    with torch.no_grad():
        parts = [
            model(
                torch.from_numpy(states[i : i + _CHUNK]).to(next(model.parameters()).dtype)
            ).numpy()
            for i in range(0, len(states), _CHUNK)
        ]
    return np.concatenate(parts)


def _single_sample(policy: Policy, states: np.ndarray, batch_actions: np.ndarray):
    """Run the first states one by one through ``act()`` and ``q_values()``, the car's path.

    Returns how often ``act()`` disagrees with ``act_batch`` and the per-reading Q-values.
    """
    n = min(SINGLE_SAMPLE_STATES, len(states))
    mismatches = sum(int(policy.act(states[i])) != int(batch_actions[i]) for i in range(n))
    return mismatches, np.stack([policy.q_values(states[i]) for i in range(n)])


def onnx_parity(policy: Policy, net: Any, states: ParityStates) -> dict[str, Any]:
    """Compare the loaded ONNX policy with the torch network on every parity state.

    The limit is ``MAX_ABS_DQ`` per unit of the largest ``|Q|`` (at least 1):
    float32 rounding alone puts Q-values of size ~100 some 1e-5 apart (the
    spacing of float32 at 64..128 is 7.6e-6), so a bare 1e-5 would fail any
    correct export of a net with the trainer's output scale. Both runtimes'
    distances from the float64 result are reported to show that noise floor.
    A greedy flip needs torch's two best Q-values within ``2 * max|dQ|``;
    such near-tie flips are counted, never hidden, and any other flip fails.
    """
    s = states.all
    q_t = _torch_q(net, s).astype(np.float32)
    q_o = np.concatenate(
        [policy.q_values_batch(s[i : i + _CHUNK]) for i in range(0, len(s), _CHUNK)]
    )
    q_exact = _torch_q(net, s, double=True)
    dq = np.abs(q_o - q_t).max(axis=1)
    q_abs_max = float(np.abs(q_t).max())
    limit = MAX_ABS_DQ * max(1.0, q_abs_max)
    top2 = np.sort(q_t, axis=1)[:, -2:]
    near_tie = (top2[:, 1] - top2[:, 0]) <= 2 * limit
    flip = q_t.argmax(axis=1) != q_o.argmax(axis=1)
    n_roll = len(states.rollout)
    report: dict[str, Any] = {"states": len(s)}
    for name, part in (("rollout", slice(0, n_roll)), ("uniform", slice(n_roll, None))):
        report[name] = {
            "states": len(dq[part]),
            "max_abs_dq": float(dq[part].max()),
            "greedy_mismatches": int(flip[part].sum()),
        }
    single, q_single = _single_sample(policy, s, q_o.argmax(axis=1))
    single_dq = float(np.abs(q_single - q_t[: len(q_single)]).max())
    report.update(
        max_abs_dq=float(dq.max()),
        max_abs_dq_limit=limit,
        states_over_abs_dq_1e5=int((dq > MAX_ABS_DQ).sum()),
        q_abs_max=q_abs_max,
        torch_max_abs_error_vs_float64=float(np.abs(q_t - q_exact).max()),
        onnx_max_abs_error_vs_float64=float(np.abs(q_o - q_exact).max()),
        greedy_mismatches=int(flip.sum()),
        greedy_mismatches_not_near_tie=int((flip & ~near_tie).sum()),
        torch_near_ties=int(near_tie.sum()),
        single_sample_states=min(SINGLE_SAMPLE_STATES, len(s)),
        single_sample_mismatches=single,
        single_sample_max_abs_dq=single_dq,
    )
    report["passed"] = (
        max(report["max_abs_dq"], single_dq) <= limit
        and report["greedy_mismatches_not_near_tie"] == 0
        and single == 0
    )
    return report


def table_parity(
    q_table: np.ndarray,
    bin_edges_m: np.ndarray,
    policy: TablePolicy,
    states: ParityStates,
    c_exe: Path | None,
    c_skip_reason: str | None = None,
) -> dict[str, Any]:
    """Greedy actions of the float table vs the loaded npz vs the compiled C lookup.

    The C lookup takes whole millimetres, so it is compared on the states
    rounded to millimetres (plus every ``m`` in 0..4001 mm on all seven
    sensors at once, which crosses every bin edge), against the float table
    at ``float32(m / 1000)`` metres.
    """
    s = states.all
    float_greedy = q_table[state_index(s, bin_edges_m)].argmax(axis=1)
    npz_actions = policy.act_batch(s)
    dequant = policy.q_values_batch(s).argmax(axis=1)
    rows_deq = policy.q_fixed.argmax(axis=1) != q_table.argmax(axis=1)
    report: dict[str, Any] = {
        "states": len(s),
        "npz_mismatches": int((npz_actions != float_greedy).sum()),
        "single_sample_states": min(SINGLE_SAMPLE_STATES, len(s)),
        "single_sample_mismatches": _single_sample(policy, s, npz_actions)[0],
        "dequantized_argmax_differs_states": int((dequant != float_greedy).sum()),
        "dequantized_argmax_differs_rows": int(rows_deq.sum()),
        "table_rows": len(q_table),
        "rows_all_tied": int((q_table == q_table[:, :1]).all(axis=1).sum()),
        "tie_rule": "lowest action id (np.argmax order: FORWARD, STOP, LEFT, RIGHT)",
    }
    sweep = np.repeat(np.arange(0, 4002)[:, None], NUM_SENSORS, axis=1)
    mm = np.concatenate([cheader.metres_to_mm(s), sweep])
    at_mm = cheader.mm_to_metres(mm)
    want = q_table[state_index(at_mm, bin_edges_m)].argmax(axis=1)
    report["npz_mm_states"] = len(mm)
    report["npz_mm_mismatches"] = int((policy.act_batch(at_mm) != want).sum())
    if c_exe is None:
        report.update(c_states=0, c_mismatches=None, c_skipped=c_skip_reason or "no C lookup")
    else:
        c_actions = cheader.run_lookup(c_exe, mm)
        report.update(c_states=len(mm), c_mismatches=int((c_actions != want).sum()), c_skipped=None)
    report["passed"] = (
        report["npz_mismatches"] == 0
        and report["single_sample_mismatches"] == 0
        and report["npz_mm_mismatches"] == 0
        and report["c_mismatches"] in (0, None)
    )
    return report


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
    import json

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


def _file_entry(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _resolve_formats(run_dir: Path, algo: str, formats: tuple[str, ...] | None) -> tuple[str, ...]:
    """The files to write; ConfigError for one this run's algorithm cannot produce."""
    tabular = algo in TABULAR_ALGOS
    if not formats:
        return ("npz", "header") if tabular else ("onnx",)
    for f in formats:
        if f not in FORMATS:
            raise ConfigError(f"unknown export format {f!r}: choose from {', '.join(FORMATS)}")
        if tabular and f == "onnx":
            raise ConfigError(
                f"{run_dir}: a {algo} run is a Q-table; export npz or header, not onnx"
            )
        if not tabular and f in ("npz", "header"):
            what = "a C header" if f == "header" else "an npz Q-table"
            raise ConfigError(
                f"{run_dir}: {what} needs a tabular run (q-learning or sarsa), "
                f"but this run is {algo}; export onnx instead"
            )
    return tuple(dict.fromkeys(formats))


def _scenario_matches(art: RunArtifacts) -> bool:
    from echodrive.sim import get_scenario, scenario_hash

    return scenario_hash(get_scenario(art.scenario)) == art.scenario_hash


def _stage_onnx(art: RunArtifacts, stage: Path, metadata: dict, states: ParityStates) -> dict:
    atomic_write_bytes(stage / ONNX_FILE, onnx_model_bytes(art.q_network, metadata))
    with load_policy(stage / ONNX_FILE) as policy:
        parity = onnx_parity(policy, art.q_network, states)
    return {
        "exporter": "torch.onnx.export(dynamo=True)",
        "opset": OPSET,
        "ir_version": IR_VERSION,
        **parity,
    }


def _stage_table(
    art: RunArtifacts, stage: Path, metadata: dict, states: ParityStates, header_q_values: bool
) -> dict:
    arrays = table_arrays(art.q_table, art.bin_edges, metadata)
    atomic_write_bytes(stage / NPZ_FILE, table_npz_bytes(arrays))
    text = cheader.render_c_header(
        bin_edges_mm=arrays["bin_edges_mm"],
        greedy_action=arrays["greedy_action"],
        metadata=metadata,
        q_fixed=arrays["q_fixed"] if header_q_values else None,
        q_scale=float(arrays["q_scale"]),
    )
    atomic_write_bytes(stage / HEADER_FILE, text.encode())
    compiler = cheader.find_c_compiler()
    with load_policy(stage / NPZ_FILE) as policy, tempfile.TemporaryDirectory() as work:
        exe, reason = None, None
        if compiler is None:
            reason = "no C compiler (cc, gcc or clang) on PATH"
        else:
            try:
                exe = cheader.compile_lookup(stage / HEADER_FILE, work, compiler)
            except subprocess.CalledProcessError as exc:
                raise RuntimeError(
                    f"generated {HEADER_FILE} does not compile: {exc.stderr.decode()[:2000]}"
                ) from exc
        parity = table_parity(art.q_table, art.bin_edges, policy, states, exe, reason)
    return {"q_scale": float(arrays["q_scale"]), "c_compiler": compiler, **parity}


def export_run(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    formats: tuple[str, ...] | None = None,
    parity_count: int = PARITY_STATES,
    seed: int = 0,
    header_q_values: bool = False,
) -> dict[str, Any]:
    """Export ``run_dir`` into ``out_dir``; return the report also written as ``export_report.json``.

    Raises:
        ModelFormatError: the run folder is unreadable, or parity failed (then
            only ``export_report.json`` is written, no policy file).
        ConfigError: a format the run cannot produce (e.g. a header for MLP-SARSA).
    """
    run_dir = Path(run_dir)
    # config.json alone settles the formats: refuse a bad request before loading torch.
    formats = _resolve_formats(run_dir, read_config(run_dir)["algo"], formats)
    if header_q_values and "header" not in formats:
        raise ConfigError(f"{run_dir}: Q-values in the header need a header export (a tabular run)")
    art = load_run(run_dir)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    metadata = make_metadata(
        algorithm=art.algo,
        iterations=art.iterations_done,
        seed=art.seed,
        scenario=art.scenario,
        scenario_hash=art.scenario_hash,
    )
    states = parity_states(art.scenario, parity_count, seed)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".export-", dir=out))
    try:
        if art.algo in TABULAR_ALGOS:
            parity = _stage_table(art, stage, metadata, states, header_q_values)
        else:
            parity = _stage_onnx(art, stage, metadata, states)
        files = {FORMAT_FILES[f]: _file_entry(stage / FORMAT_FILES[f]) for f in formats}
        report = {
            "format": REPORT_FORMAT,
            "run_dir": str(art.run_dir),
            "metadata": metadata,
            "scenario_hash_matches_this_version": _scenario_matches(art),
            "parity_seed": seed,
            "files": files,
            "parity": parity,
            "passed": bool(parity["passed"]),
        }
        if report["passed"]:
            for name in files:
                os.replace(stage / name, out / name)
            write_json_atomic(out / REPORT_FILE, report)
            (out / FAILED_REPORT_FILE).unlink(missing_ok=True)
        else:  # its own name: a previous export's files and report stay consistent
            write_json_atomic(out / FAILED_REPORT_FILE, report)
        _fsync_dir(out)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    if not report["passed"]:
        raise ModelFormatError(
            f"{art.run_dir}: exported policy failed its parity check; no policy file was "
            f"written, see {out / FAILED_REPORT_FILE}"
        )
    return report


def _fsync_dir(path: Path) -> None:
    """Make the renames durable (a car may lose power right after an export)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
