"""``echodrive export``: a trained run -> files the car (or a microcontroller) can run.

- MLP-SARSA -> ``policy.onnx`` (input scaling inside the graph, metadata in
  ``metadata_props``; written by ``model_writers.onnx_model_bytes``).
- Q-learning / SARSA -> ``qtable.npz`` and the C header ``qtable.h``
  (``model_writers.make_qtable``, ``cheader.render_c_header``).

The files' names, schema and metadata are
:mod:`echodrive.deploy.model_format`. Every export measures parity on
``parity_count`` states (:mod:`echodrive.train.parity`) by loading the
written bytes with the car's own loader, and records it in
``export_report.json``. Files are built in a hidden staging folder inside the
output folder and renamed into place only when every check has passed, so a
failed export leaves no policy file behind, only ``export_report.failed.json``
saying why (a previous export's files and report in the folder stay as they were).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from echodrive.atomic import atomic_write_bytes, fsync_folder, write_json_atomic
from echodrive.deploy.model_format import (
    FAILED_REPORT_FILE,
    HEADER_FILE,
    NPZ_FILE,
    ONNX_FILE,
    REPORT_FILE,
    ExportFormat,
    make_metadata,
)
from echodrive.deploy.policy import load_policy
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.train import cheader, model_writers
from echodrive.train.checkpoint import RunArtifacts, load_run, read_config
from echodrive.train.learners import TABULAR_ALGOS, learner_spec
from echodrive.train.learners.base import recovery_for
from echodrive.train.parity import (
    PARITY_STATES,
    ParityStates,
    onnx_parity,
    parity_states,
    table_parity,
)

REPORT_FORMAT = "echodrive-export-report"
ONNX_EXPORTER = "torch.onnx.export(dynamo=True)"


def _file_entry(path: Path) -> dict[str, Any]:
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _resolve_formats(
    run_dir: Path, algo: str, formats: tuple[str, ...] | None
) -> tuple[ExportFormat, ...]:
    """The files to write; ConfigError for one this run's algorithm cannot produce."""
    spec = learner_spec(algo)
    possible = tuple(ExportFormat(f) for f in spec.export_formats)
    if not formats:
        return possible
    choices = [f.value for f in ExportFormat]
    for f in formats:
        if f not in choices:
            raise ConfigError(f"unknown export format {f!r}: choose from {', '.join(choices)}")
        if f in possible:
            continue
        if spec.tabular:
            raise ConfigError(
                f"{run_dir}: a {algo} run is a Q-table; export "
                f"{' or '.join(p.value for p in possible)}, not {f}"
            )
        what = "a C header" if f == ExportFormat.HEADER else "an npz Q-table"
        raise ConfigError(
            f"{run_dir}: {what} needs a tabular run ({' or '.join(TABULAR_ALGOS)}), "
            f"but this run is {algo}; export {' or '.join(p.value for p in possible)} instead"
        )
    return tuple(dict.fromkeys(ExportFormat(f) for f in formats))


def run_metadata(art: RunArtifacts) -> dict[str, Any]:
    """The metadata the exported files of ``art`` carry (see ``model_format.make_metadata``)."""
    return make_metadata(
        algorithm=art.algo,
        iterations=art.iterations_done,
        seed=art.seed,
        scenario=art.scenario,
        scenario_hash=art.scenario_hash,
        shield=art.shield,
        recovery=recovery_for(art.scenario),
    )


def _scenario_matches(art: RunArtifacts) -> bool:
    from echodrive.sim import get_scenario, scenario_hash

    return scenario_hash(get_scenario(art.scenario)) == art.scenario_hash


def _stage_onnx(art: RunArtifacts, stage: Path, metadata: dict, states: ParityStates) -> dict:
    atomic_write_bytes(stage / ONNX_FILE, model_writers.onnx_model_bytes(art.q_network, metadata))
    with load_policy(stage / ONNX_FILE) as policy:
        parity = onnx_parity(policy, art.q_network, states, shield=art.shield)
    return {
        "exporter": ONNX_EXPORTER,
        "opset": model_writers.OPSET,
        "ir_version": model_writers.IR_VERSION,
        **parity,
    }


def _stage_table(
    art: RunArtifacts, stage: Path, metadata: dict, states: ParityStates, header_q_values: bool
) -> dict:
    table = model_writers.make_qtable(art.q_table, art.bin_edges, metadata)
    atomic_write_bytes(stage / NPZ_FILE, model_writers.qtable_npz_bytes(table))
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm,
        action_order=table.action_order,
        metadata=metadata,
        q_fixed=table.q_fixed if header_q_values else None,
        q_scale=table.q_scale,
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
        parity = table_parity(
            art.q_table, art.bin_edges, policy, states, exe, reason, shield=art.shield
        )
    return {"q_scale": table.q_scale, "c_compiler": compiler, **parity}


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
            only ``export_report.failed.json`` is written, no policy file).
        ConfigError: a format the run cannot produce (e.g. a header for MLP-SARSA).
    """
    run_dir = Path(run_dir)
    # config.json alone settles the formats: refuse a bad request before loading torch.
    formats = _resolve_formats(run_dir, read_config(run_dir)["algo"], formats)
    if header_q_values and ExportFormat.HEADER not in formats:
        raise ConfigError(f"{run_dir}: Q-values in the header need a header export (a tabular run)")
    art = load_run(run_dir)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    metadata = run_metadata(art)
    states = parity_states(art.scenario, parity_count, seed)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".export-", dir=out))
    try:
        if art.learner.tabular:
            parity = _stage_table(art, stage, metadata, states, header_q_values)
        else:
            parity = _stage_onnx(art, stage, metadata, states)
        files = {f.file_name: _file_entry(stage / f.file_name) for f in formats}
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
        fsync_folder(out)  # a car may lose power right after an export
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
