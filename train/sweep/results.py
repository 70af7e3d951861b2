"""A sweep's results: ``results.csv``, ``results.json``, the table, per-config spread, plots.

One row per trial: its name, status, seed and swept values, the held-out
scores (``spec.SCORES``), the counts and its run folder; a failed trial keeps
its one-line error. A configuration is one set of swept values; its mean,
sample standard deviation, minimum and maximum are taken over the seeds that
finished. The best trial and configuration are ranked by ``spec.metric``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from echodrive.atomic import atomic_write_bytes, write_json_atomic
from echodrive.train.sweep.space import format_value, sweepable_fields, to_json
from echodrive.train.sweep.spec import SCORES, SweepSpec
from echodrive.train.sweep.tuner import TrialOutcome

RESULTS_CSV = "results.csv"
RESULTS_JSON = "results.json"
RESULTS_FORMAT = "echodrive-sweep-results"
PLOTS_DIR = "plots"
COUNT_COLUMNS = ("tp", "fp", "fn", "km_driven")
RUN_COLUMNS = ("train_f1", "train_f1_window", "iterations_done", "started_at_episode",
               "train_wall_s", "eval_wall_s", "trial_wall_s", "trial_cpu_s",
               "numba_threads", "torch_threads", "run_dir", "host")  # fmt: skip


def _finite(x: Any) -> float | None:
    if x is None or isinstance(x, bool):
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def trial_rows(spec: SweepSpec, outcomes: Sequence[TrialOutcome]) -> list[dict[str, Any]]:
    """One JSON-ready row per trial."""
    rows = []
    for o in outcomes:
        row: dict[str, Any] = {"trial": o.name, "status": o.status, "seed": o.seed}
        row.update({n: to_json(o.values.get(n)) for n in spec.swept})
        row.update({c: o.metrics.get(c) for c in (*SCORES, *COUNT_COLUMNS, *RUN_COLUMNS)})
        row["error"] = o.error
        rows.append(row)
    return rows


def _spread(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None, "min": None, "max": None}
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else None,
        "min": min(values),
        "max": max(values),
    }


def config_groups(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per configuration: its values, seeds, failures and each score's mean and spread."""
    groups: dict[str, dict[str, Any]] = {}
    for row in rows:
        key = json.dumps([row[n] for n in spec.swept])
        g = groups.setdefault(key, {"values": {n: row[n] for n in spec.swept}, "rows": []})
        g["rows"].append(row)
    out = []
    for g in groups.values():
        ok = [r for r in g["rows"] if r["status"] == "ok"]
        out.append(
            {
                "values": g["values"],
                "seeds": sorted(r["seed"] for r in ok),
                "trials": len(ok),
                "failed": len(g["rows"]) - len(ok),
                "scores": {
                    s: _spread([v for r in ok if (v := _finite(r[s])) is not None]) for s in SCORES
                },
            }
        )
    return out


def _better(metric: str, a: float, b: float) -> bool:
    return a > b if SCORES[metric] == "max" else a < b


def best_trial(rows: list[dict[str, Any]], metric: str) -> dict[str, Any] | None:
    """The finished trial with the best ``metric`` (the first by name on a tie)."""
    best = None
    for row in rows:
        v = _finite(row[metric]) if row["status"] == "ok" else None
        if v is not None and (best is None or _better(metric, v, _finite(best[metric]))):
            best = row
    return best


def best_config(groups: list[dict[str, Any]], metric: str) -> dict[str, Any] | None:
    """The configuration with the best mean ``metric`` over its seeds."""
    best = None
    for g in groups:
        v = g["scores"][metric]["mean"]
        if v is not None and (best is None or _better(metric, v, best["scores"][metric]["mean"])):
            best = g
    return best


def _cell(value: Any) -> str:
    if value is None:
        return ""
    return format_value(value) if isinstance(value, list) else str(value)


def write_results(spec: SweepSpec, rows, groups, extra: dict[str, Any]) -> list[Path]:
    """``results.csv`` (one row per trial) and ``results.json`` (rows, configs, best)."""
    columns = ["trial", "status", "seed", *spec.swept, *SCORES, *COUNT_COLUMNS, *RUN_COLUMNS]
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow([*columns, "error"])
    writer.writerows([[_cell(r[c]) for c in columns] + [r["error"] or ""] for r in rows])
    csv_path, json_path = spec.out / RESULTS_CSV, spec.out / RESULTS_JSON
    atomic_write_bytes(csv_path, buf.getvalue().encode("utf-8"))
    write_json_atomic(
        json_path,
        {
            "format": RESULTS_FORMAT,
            "spec": spec.to_json(),
            "metric": spec.metric,
            "metric_better": SCORES[spec.metric],
            "trials": rows,
            "configs": groups,
            "best_trial": best_trial(rows, spec.metric),
            "best_config": best_config(groups, spec.metric),
            **extra,
        },
    )
    return [csv_path, json_path]


def _num(v: float | None, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_table(spec: SweepSpec, rows, groups) -> str:
    """The closing table: every trial, every configuration's mean ± std, the best run folder."""
    short = {"f1": "F1", "f1_progress": "F1 prog", "collisions_per_km": "coll/km",
             "collision_free_km_median": "free km"}  # fmt: skip
    width = max([len("trial"), *(len(r["trial"]) for r in rows)])
    lines = [f"{'trial':<{width}}  " + "  ".join(f"{short[s]:>8}" for s in SCORES) + "  status"]
    for r in rows:
        scores = "  ".join(f"{_num(_finite(r[s])):>8}" for s in SCORES)
        lines.append(f"{r['trial']:<{width}}  {scores}  {r['status']}")
    lines.append(f"per configuration, mean ± std over seeds ({spec.metric}):")
    for g in groups:
        values = " ".join(f"{n}={format_value(v)}" for n, v in g["values"].items()) or "(defaults)"
        s = g["scores"][spec.metric]
        spread = f" ± {_num(s['std'])}" if s["std"] is not None else ""
        failed = f", {g['failed']} failed" if g["failed"] else ""
        seeds = ",".join(map(str, g["seeds"])) or "none"
        lines.append(f"  {values}: {_num(s['mean'])}{spread} (seeds {seeds}{failed})")
    best = best_trial(rows, spec.metric)
    if best is not None:
        lines.append(
            f"best trial: {best['trial']} ({spec.metric} {_num(_finite(best[spec.metric]))}) "
            f"-> {best['run_dir']}"
        )
    else:
        lines.append(f"best trial: none (no finished trial has a {spec.metric})")
    lines += [f"failed: {r['trial']}: {r['error']}" for r in rows if r["status"] != "ok"]
    return "\n".join(lines)


def write_plots(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[Path]:
    """``plots/<name>.png``: each swept hyperparameter against ``spec.metric``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from echodrive.train.learners import learner_spec

    kinds = {
        n: f.kind for n, f in sweepable_fields(learner_spec(spec.algo).hyperparameters).items()
    }
    log_names = {n for n, d in spec.sample if d.log_scale}
    ok = [r for r in rows if r["status"] == "ok" and _finite(r[spec.metric]) is not None]
    (spec.out / PLOTS_DIR).mkdir(parents=True, exist_ok=True)
    written = []
    for name in spec.swept:
        numeric = kinds[name] in ("float", "int")
        xs_raw = [r[name] for r in ok]
        if numeric:
            xs = [float(x) for x in xs_raw]
            labels = None
        else:
            labels = sorted({format_value(x) for x in xs_raw})
            xs = [float(labels.index(format_value(x))) for x in xs_raw]
        ys = [_finite(r[spec.metric]) for r in ok]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.scatter(xs, ys, alpha=0.6, label="trial")
        by_x: dict[float, list[float]] = {}
        for x, y in zip(xs, ys, strict=True):
            by_x.setdefault(x, []).append(y)
        if by_x:
            mx = sorted(by_x)
            ax.plot(mx, [statistics.fmean(by_x[x]) for x in mx], "o-", color="C1", label="mean")
        if numeric and xs and (name in log_names or (min(xs) > 0 and max(xs) >= 100 * min(xs))):
            ax.set_xscale("log")
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
        ax.set(xlabel=name, ylabel=spec.metric, title=f"{spec.metric} against {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=100, bbox_inches="tight")
        plt.close(fig)
        path = spec.out / PLOTS_DIR / f"{name}.png"
        atomic_write_bytes(path, png.getvalue())
        written.append(path)
    return written
