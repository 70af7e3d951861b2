"""``metrics.csv``: one row per finished training episode, written as the run goes.

Rows are appended and fsynced at every checkpoint; ``--resume`` trims the file
back to the checkpoint's episode count (``truncate_metrics``). Every column
but ``wall_s`` depends only on the run's config and seed, so two runs of the
same config and seed write the same rows apart from that one.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

from echodrive.atomic import atomic_write_bytes
from echodrive.errors import ModelFormatError
from echodrive.sim.outcomes import Outcome
from echodrive.train.metrics import ProgressOutcome


@dataclass(frozen=True)
class EpisodeRecord:
    """One row of ``metrics.csv``: a finished training episode."""

    episode: int  # 1-based finishing order, the paper's iteration
    outcome: Outcome
    tp: int
    fp: int
    fn: int
    f1: float
    f1_window: float
    steps: int
    distance_m: float  # [m] odometer
    episode_return: float  # the learner's return, shaping terms included
    epsilon: float
    loss: float | None  # mean MLP-SARSA training loss since the previous row
    progress_m: float  # [m] along the lanes
    progress_outcome: ProgressOutcome
    np_count: int  # cumulative NP episodes (TP with progress = tp - np)
    f1_progress: float
    f1_progress_window: float
    frames: int  # cumulative training env steps when this episode was counted
    wall_s: float  # training wall-clock so far (the only non-deterministic column)


METRICS_COLUMNS: tuple[str, ...] = (
    "episode",
    "outcome",
    "tp",
    "fp",
    "fn",
    "f1",
    "f1_window",
    "steps",
    "distance_m",
    "return",
    "epsilon",
    "loss",
    "progress_m",
    "progress_outcome",
    "np",
    "f1_progress",
    "f1_progress_window",
    "frames",
    "wall_s",
)


def _row(rec: EpisodeRecord) -> list[str]:
    loss = "" if rec.loss is None else f"{rec.loss:.6g}"
    return [
        str(rec.episode),
        rec.outcome.name,
        str(rec.tp),
        str(rec.fp),
        str(rec.fn),
        f"{rec.f1:.6f}",
        f"{rec.f1_window:.6f}",
        str(rec.steps),
        f"{rec.distance_m:.3f}",
        f"{rec.episode_return:.1f}",
        f"{rec.epsilon:.5f}",
        loss,
        f"{rec.progress_m:.3f}",
        rec.progress_outcome.name,
        str(rec.np_count),
        f"{rec.f1_progress:.6f}",
        f"{rec.f1_progress_window:.6f}",
        str(rec.frames),
        f"{rec.wall_s:.3f}",
    ]


def append_metrics(path: str | Path, records: list[EpisodeRecord]) -> None:
    """Append rows (writing the header first if the file is new) and fsync."""
    path = Path(path)
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        if new:
            writer.writerow(METRICS_COLUMNS)
        writer.writerows(_row(r) for r in records)
        f.flush()
        os.fsync(f.fileno())


def read_metrics(path: str | Path) -> list[dict[str, str]]:
    """Rows of a ``metrics.csv`` as dicts; ModelFormatError if it is not one."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelFormatError(f"{path}: unreadable metrics ({exc})") from None
    reader = csv.DictReader(io.StringIO(text))
    if tuple(reader.fieldnames or ()) != METRICS_COLUMNS:
        raise ModelFormatError(f"{path}: header is not echodrive's metrics columns")
    return list(reader)


def truncate_metrics(path: str | Path, episodes: int) -> None:
    """Keep only rows 1..``episodes`` (atomically), dropping rows a killed run wrote after
    its last checkpoint and any half-written last line."""
    path = Path(path)
    if not path.exists():
        if episodes:
            raise ModelFormatError(f"{path}: missing, but the checkpoint has {episodes} episodes")
        return
    kept: list[list[str]] = []
    with open(path, newline="", encoding="utf-8") as f:
        for i, row in enumerate(csv.reader(f)):
            if i == 0:
                if tuple(row) != METRICS_COLUMNS:
                    raise ModelFormatError(f"{path}: header is not echodrive's metrics columns")
                continue
            if len(row) == len(METRICS_COLUMNS) and row[0].isdigit() and int(row[0]) <= episodes:
                kept.append(row)
    if len(kept) != episodes or any(int(r[0]) != i + 1 for i, r in enumerate(kept)):
        raise ModelFormatError(
            f"{path}: has {len(kept)} usable rows but the checkpoint has {episodes} episodes"
        )
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(METRICS_COLUMNS)
    writer.writerows(kept)
    atomic_write_bytes(path, buf.getvalue().encode("utf-8"))
