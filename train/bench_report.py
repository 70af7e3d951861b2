"""What ``echodrive bench paper`` prints: its tables, targets, spread over seeds and closing note.

Every reading of the paper's F1 (``metrics.py``) is printed beside the
paper's Table 1 and Table 3 rows, learners and baselines alike, so a reader
sees what each reading rewards: the per-frame reading pays a car that never
crashes however little it drives, the per-episode one pays surviving 1,000
steps, and only the progress reading asks the car to drive its roads.
"""

from __future__ import annotations

import statistics
from typing import Any

from echodrive.train.paper import (
    TABLE1,
    TABLE3,
    TARGET_BENCH_WALL_S,
    TARGET_COLLISION_FREE_KM,
    TARGET_COLLISIONS_PER_KM,
    TARGET_RECOVERY_BASELINE_FACTOR,
    TARGET_RULE_FACTOR,
    TARGET_SENSOR_COLLISION_FREE_KM,
    TARGET_TABULAR_COLLISION_FREE_KM,
    TARGET_TABULAR_RECOVERY_BASELINE_FACTOR,
)

NAN = float("nan")
#: The scripted baseline that drives with the recovery manoeuvres (``bench.RECOVERY_BASELINE_ROW``).
RECOVERY_ROW = "rule+recovery"


def _num(x: float | None, width: int = 8, digits: int = 4) -> str:
    return f"{NAN if x is None else x:>{width}.{digits}f}"


def free_drive(entry: dict[str, Any]) -> dict[str, Any]:
    """The continuing-drive figures of an entry's evaluation ({} if it was skipped)."""
    return entry.get("eval", {}).get("free_drive", {})


def headline(entry: dict[str, Any]) -> dict[str, float | None]:
    """The figures whose mean and spread over training seeds ``bench paper`` reports."""
    frame = entry.get("frame", {}).get("f1_at", {})
    fd = free_drive(entry)
    return {
        "f1_episode": entry.get("f1"),
        "f1_frame_17500": frame.get("17500"),
        "f1_progress": entry.get("progress", {}).get("f1"),
        "eval_f1_progress": entry["eval"]["progress"]["f1"],
        "collision_free_progress_km_median": fd.get("progress_km_median"),
        "collision_free_odometer_km_median": fd.get("odometer_km_median"),
        "collisions_per_progress_km": fd.get("collisions_per_progress_km"),
        "progress_km_per_incident": fd.get("progress_km_per_incident"),
        "sensor_collision_free_progress_km_median": entry.get("eval_sensor", {})
        .get("free_drive", {})
        .get("progress_km_median"),
    }


def spread(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean, sample standard deviation, min and max of each headline figure over ``runs``."""
    out: dict[str, dict[str, Any]] = {}
    for key in headline(runs[0]):
        values = [headline(r)[key] for r in runs]
        known = [v for v in values if v is not None]
        out[key] = {
            "values": values,
            "mean": statistics.fmean(known) if known else None,
            "std": statistics.stdev(known) if len(known) > 1 else None,
            "min": min(known) if known else None,
            "max": max(known) if known else None,
        }
    return out


def _table1(name: str, entry: dict[str, Any]) -> list[str]:
    lines = []
    episode, frame = entry.get("tp_fp_fn_at", {}), entry.get("frame", {}).get("tp_fp_fn_at", {})
    progress = entry.get("progress", {}).get("tp_fp_fn_np_at", {})
    for it in sorted({*episode, *frame, *progress}, key=int):
        e, f, p = episode.get(it), frame.get(it), progress.get(it)
        cells = "".join(f"{x:>7}" for x in e) + _num(entry["f1_at"][it]) if e else " " * 29
        cells += " |" + ("".join(f"{x:>7}" for x in f) + _num(entry["frame"]["f1_at"][it])
                         if f else " " * 29)  # fmt: skip
        cells += " |" + ("".join(f"{x:>7}" for x in p) + _num(entry["progress"]["f1_at"][it])
                         if p else " " * 36)  # fmt: skip
        paper = TABLE1.get(name, {}).get(int(it))
        ref = "".join(f"{x:>7}" for x in paper[:3]) + _num(paper[3]) if paper else ""
        lines.append(f"{name:<11}{it:>6} | {cells} | {ref}")
    return lines


def tables(result: dict[str, Any]) -> str:
    """Table 1 and Table 3 in every reading, ours beside the paper's."""
    rows = {**result["algorithms"], **result["baselines"]}
    head = "TP     FP     FN      F1"
    lines = [
        "Table 1, cumulative: per-episode (iteration = episode) | per-frame (iteration = "
        "env step) | with progress (NP: uncrashed, under 50% of FORWARD's progress) | paper",
        f"{'':<11}{'iter':>6} |    {head} |    {head} |    TP     FP     FN     NP      F1"
        f" |    {head}",
    ]
    for name, entry in rows.items():
        lines += _table1(name, entry)
    lines += [
        "",
        "Table 3 (17,500 training iterations; greedy evaluation on held-out seeds; "
        "continuing drives to the first collision)",
        f"{'':<11} | {'paper':>7} | {'episode':>7} {'frame':>7} {'progr.':>7} | "
        f"{'eval F1':>7} {'progr.':>7} | {'free km':>8} {'odo km':>8} {'coll/km':>8} {'km/inc':>7}",
    ]
    for name, entry in rows.items():
        paper = TABLE3.get(name)
        fd = free_drive(entry)
        h = headline(entry)
        lines.append(
            f"{name:<11} | {_num(paper[3] if paper else None, 7)} | "
            f"{_num(h['f1_episode'], 7)} {_num(h['f1_frame_17500'], 7)} {_num(h['f1_progress'], 7)}"
            f" | {_num(entry['eval']['f1'], 7)} {_num(h['eval_f1_progress'], 7)} | "
            f"{_num(fd.get('progress_km_median'), 8, 3)} {_num(fd.get('odometer_km_median'), 8, 3)}"
            f" {_num(fd.get('collisions_per_progress_km'), 8, 3)}"
            f" {_num(fd.get('progress_km_per_incident'), 7, 3)}"
        )
    sensor_rows = {n: e["eval_sensor"] for n, e in rows.items() if "eval_sensor" in e}
    for name, ev in sensor_rows.items():
        fd = ev.get("free_drive", {})
        lines.append(
            f"{(name + ' *'):<11} | {'':>7} | {'':>7} {'':>7} {'':>7} | {_num(ev['f1'], 7)} "
            f"{_num(ev['progress']['f1'], 7)} | {_num(fd.get('progress_km_median'), 8, 3)} "
            f"{_num(fd.get('odometer_km_median'), 8, 3)} "
            f"{_num(fd.get('collisions_per_progress_km'), 8, 3)} "
            f"{_num(fd.get('progress_km_per_incident'), 7, 3)}"
        )
    lines.append(
        "free km: median collision-free progress [km] (up to 20 km); odo km: the odometer of "
        "the same drives; coll/km: collisions per km of progress; km/inc: km of progress per "
        "collision or stall (5 minutes without 1 m of progress)"
        + (f"; * evaluated in {result['sensor_scenario']}" if sensor_rows else "")
    )
    spreads = result.get("spread")
    if spreads:
        lines += ["", f"Over training seeds {result['train_seeds']}: mean [min, max]"]
        for algo, figures in spreads.items():
            cells = ", ".join(
                f"{k} {_num(v['mean'], 0, 4).strip()} [{_num(v['min'], 0, 4).strip()}, "
                f"{_num(v['max'], 0, 4).strip()}]"
                for k, v in figures.items()
            )
            lines.append(f"{algo:<11} {cells}")
    return "\n".join(lines)


def _learner_targets(
    algo: str,
    entry: dict[str, Any],
    rule_rate: float | None,
    scripted_km: float | None,
    rule_row: str = "rule",
) -> dict:
    """``algo``'s targets on one run; ``rule_rate`` the collisions per km of the scripted
    baseline ``rule_row`` it is held to, ``scripted_km`` the recovering scripted
    baseline's km of progress per incident."""
    h = headline(entry)
    out: dict[str, bool] = {}
    paper_f1 = TABLE3[algo][3]
    out[f"{algo}_f1_progress_ge_{paper_f1}"] = (h["f1_progress"] or 0.0) >= paper_f1
    km = TARGET_COLLISION_FREE_KM if algo == "mlp-sarsa" else TARGET_TABULAR_COLLISION_FREE_KM
    free = h["collision_free_progress_km_median"]
    if free is not None:
        out[f"{algo}_collision_free_progress_km_ge_{km:g}"] = free >= km
    rate = h["collisions_per_progress_km"]
    if algo == "mlp-sarsa" and free is not None:
        out[f"{algo}_collisions_per_progress_km_le_{TARGET_COLLISIONS_PER_KM:g}"] = (
            rate is not None and rate <= TARGET_COLLISIONS_PER_KM
        )
    sensor_free = h["sensor_collision_free_progress_km_median"]
    if algo == "mlp-sarsa" and sensor_free is not None:
        out[f"{algo}_sensor_collision_free_progress_km_ge_{TARGET_SENSOR_COLLISION_FREE_KM:g}"] = (
            sensor_free >= TARGET_SENSOR_COLLISION_FREE_KM
        )
    if rule_rate is not None and free is not None:
        out[f"{algo}_collisions_per_progress_km_le_{rule_row}_over_{TARGET_RULE_FACTOR:g}"] = (
            rate is not None and rate <= rule_rate / TARGET_RULE_FACTOR
        )
    per_incident = h["progress_km_per_incident"]
    if scripted_km is not None and free is not None:
        factor = (
            TARGET_RECOVERY_BASELINE_FACTOR
            if algo == "mlp-sarsa"
            else TARGET_TABULAR_RECOVERY_BASELINE_FACTOR
        )
        # None: no incident at all in the drives, which beats any finite figure.
        out[f"{algo}_km_per_incident_ge_{factor:g}x_scripted_recovery"] = (
            per_incident is None or per_incident >= factor * scripted_km
        )
    return out


def targets(result: dict[str, Any], per_seed: dict[str, list[dict[str, Any]]]) -> dict[str, bool]:
    """Each target of the benchmark (``paper.py``): met or not.

    With several training seeds every learner target must hold for every seed. The
    learners' collisions per km are held to the scripted baseline that drives as they
    do: with the recovery manoeuvres when they were evaluated with them (``rule`` alone
    parks by the first wall, and its zero collisions in a few metres are no yardstick).
    A bench that reused finished runs (``--reuse``) did not time their training, so it
    has no wall-clock target.
    """
    scripted = result["baselines"].get(RECOVERY_ROW)
    rule_row = RECOVERY_ROW if scripted and result.get("recovery") == "on" else "rule"
    rule_rate = headline(result["baselines"][rule_row])["collisions_per_progress_km"]
    scripted_km = headline(scripted)["progress_km_per_incident"] if scripted else None
    out: dict[str, bool] = {}
    for algo, runs in per_seed.items():
        for entry in runs:
            for key, ok in _learner_targets(algo, entry, rule_rate, scripted_km, rule_row).items():
                out[key] = out.get(key, True) and ok
    if not result.get("reused"):
        out[f"bench_wall_le_{TARGET_BENCH_WALL_S:.0f}_s"] = result["wall_s"] <= TARGET_BENCH_WALL_S
    return out


def closing_note(result: dict[str, Any]) -> str:
    """What the measured numbers say about any missed target (nothing here is assumed)."""
    missed = [k for k, ok in result["targets"].items() if not ok]
    if not missed:
        return "all targets met"
    parts = [f"targets missed: {', '.join(missed)}."]
    for name, entry in {**result["algorithms"], **result["baselines"]}.items():
        h = headline(entry)
        parts.append(
            f"{name}: F1 with progress {_num(h['f1_progress'], 0).strip()} "
            f"(NP {entry.get('progress', {}).get('np')}, FP {entry.get('fp')}, "
            f"FN {entry.get('fn')}), median collision-free progress "
            f"{_num(h['collision_free_progress_km_median'], 0, 3).strip()} km, "
            f"{_num(h['collisions_per_progress_km'], 0, 3).strip()} collisions per km of progress."
        )
    if any(k.startswith("bench_wall") for k in missed):
        parts.append(
            f"Wall-clock {result['wall_s']:.0f} s at load average {result['load_average']} "
            "(two cores shared with other jobs)."
        )
    return " ".join(parts)
