"""``echodrive export RUN_DIR --out DIR``: write the car's policy files and their parity report.

Only argparse and the stdlib load at module level; the format's names and
defaults load when the parser is built, torch, onnx and the simulator inside
the command.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import numpy as np

from echodrive.layout import Action

#: Above this share of never-trained table rows the export warns.
UNTRAINED_WARN_FRACTION = 0.5


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` subcommand."""
    from echodrive.deploy.model_format import ExportFormat
    from echodrive.train.parity import PARITY_STATES

    p = subparsers.add_parser(
        "export",
        help="export a run: MLP -> policy.onnx, Q-table -> qtable.npz + qtable.h",
        description=(
            "Export a trained run for the car. MLP-SARSA runs give policy.onnx; "
            "Q-learning and SARSA runs give qtable.npz and the C header qtable.h. "
            "Parity with the trained model is measured and written to export_report.json; "
            "on failure no policy file is written."
        ),
    )
    p.add_argument("run_dir", type=Path, help="run folder written by `echodrive train`")
    p.add_argument("--out", required=True, type=Path, help="folder for the exported files")
    p.add_argument(
        "--format",
        action="append",
        choices=[f.value for f in ExportFormat],
        dest="formats",
        help="file to write (repeatable; default: onnx for MLP-SARSA, npz and header for tables)",
    )
    p.add_argument(
        "--header-q-values",
        action="store_true",
        help="also put the int16 fixed-point Q-values in qtable.h (8x the greedy table's flash: int16 x 4 vs one byte)",
    )
    p.add_argument(
        "--parity-states",
        type=int,
        default=PARITY_STATES,
        help=f"states in the parity check, half from rollouts (default {PARITY_STATES})",
    )
    p.add_argument("--parity-seed", type=int, default=0, help="seed of the parity states")
    p.add_argument("--json", action="store_true", help="print the whole report as JSON")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    """Run the export and print file sizes and parity figures."""
    from echodrive.deploy.model_format import REPORT_FILE
    from echodrive.paths import output_dir
    from echodrive.train.export import export_run

    created = not args.out.exists()
    output_dir(args.out, "--out")  # a file in the way or no write access: refused before torch
    try:
        report = export_run(
            args.run_dir,
            args.out,
            formats=tuple(args.formats or ()),
            parity_count=args.parity_states,
            seed=args.parity_seed,
            header_q_values=args.header_q_values,
        )
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                args.out.rmdir()  # only if the failed export left nothing in it
        raise
    _warn_untrained(report["parity"])
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
        return 0
    for name, entry in report["files"].items():
        print(f"{args.out / name}: {entry['bytes']:,} bytes")
    p = report["parity"]
    if "max_abs_dq" in p:
        print(
            f"parity (ONNX vs torch, {p['states']:,} states): max |dQ| {p['max_abs_dq']:.3g} "
            f"(limit {p['max_abs_dq_limit']:g}), greedy mismatches {p['greedy_mismatches']} "
            f"({p['greedy_mismatches_not_near_tie']} not at a near-tie; "
            f"{p['torch_near_ties']} near-ties in torch), "
            f"one-reading act(): {p['single_sample_mismatches']} mismatches of "
            f"{p['single_sample_states']:,}, max |dQ| {p['single_sample_max_abs_dq']:.3g}"
        )
    else:
        c = (
            f"{p['c_mismatches']} of {p['c_states']:,} readings in whole millimetres, "
            "as the C header takes them"
            if p["c_mismatches"] is not None
            else f"skipped: {p['c_skipped']}"
        )
        print(
            f"parity (float table vs npz, {p['states']:,} states): greedy mismatches "
            f"{p['npz_mismatches']}; C lookup mismatches {c}; dequantised argmax differs on "
            f"{p['dequantized_argmax_differs_rows']} of {p['table_rows']:,} rows "
            f"({p['rows_all_tied']:,} rows all tied -> lowest action id)"
        )
    shield = np.asarray(p["loaded_shield_m"], dtype=np.float32)
    print(
        "safety shield: "
        + (
            f"moving needs {shield[Action.FORWARD, 3]:.3f} m straight ahead, "
            f"{shield[Action.FORWARD, 0]:.3f} m at -75 deg (table of 4 x 7 in the metadata)"
            if shield.any()
            else "off"
        )
        + f"; matches training: {p['shield_matches']}"
    )
    print(f"report: {args.out / REPORT_FILE} (passed: {report['passed']})")
    return 0


def _warn_untrained(parity: dict) -> None:
    """Say on stderr when most of an exported table was never trained."""
    rows, tied = parity.get("table_rows"), parity.get("rows_all_tied")
    if not rows or tied is None or tied / rows <= UNTRAINED_WARN_FRACTION:
        return
    print(
        f"echodrive: warning: {tied:,} of {rows:,} table rows ({tied / rows:.0%}) were never "
        "trained (all four Q-values equal), so the car drives FORWARD in those states; "
        "train longer (more --iterations) before trusting this table",
        file=sys.stderr,
    )
