"""The paper's F1 over a training run in three readings (``metrics_csv.py`` writes the rows).

Table 1's TP + FP + FN equals the iteration count, and the paper says both
"for ii to maxIteration" (an iteration is an episode) and "17500 km where
each frame is considered as 1 km" (an iteration is a frame), so the F1 is
kept in both readings, plus a stricter one that asks for progress:

- per-episode (``episode``): each finished training episode is one outcome
  (``sim.outcomes``: TP reached the step limit uncrashed, FP ended on an
  obstacle, FN on a border), cumulative over the run, exploration included;
- per-frame (``frame``): each env step of training is one outcome (TP a step
  without collision, FP / FN a step that collides with an obstacle / a
  border), cumulative from the first frame; the paper's figure is the count
  at 17,500 frames;
- per-episode with progress (``progress``): TP only for an episode that
  reached the step limit uncrashed *and* made at least ``PROGRESS_FRACTION``
  of the progress constant FORWARD would make in its steps
  (``0.5 * ego_speed * steps * dt``); an uncrashed episode short of that is
  NP ("no progress"), a miss counted like FN: ``F1 = 2 TP / (2 TP + FP + FN
  + NP)``. A car that parks is never TP here, so the ``stop`` baseline scores 0.

Table 1 itself is not internally cumulative (FP falls from 3,345 at 8,000
iterations to 1,982 at 12,000, and its 8,000 row sums to 8,574), so a
trailing-window F1 over the last ``window`` episodes is kept beside the
cumulative ones.
"""

from __future__ import annotations

import collections
import enum
from typing import Any

import numpy as np

from echodrive.sim.outcomes import Collision, Outcome, outcome_of

#: Iterations (episodes, or frames in the per-frame reading) at which Table 1 reports.
TABLE1_ITERATIONS: tuple[int, ...] = (4000, 8000, 12000, 16000, 17500)
DEFAULT_WINDOW = 1000  # [episodes] of the trailing-window F1
#: An uncrashed episode is TP with progress only with at least this share of
#: the progress constant FORWARD would make in the same number of steps.
PROGRESS_FRACTION = 0.5
READINGS: tuple[str, ...] = ("episode", "frame", "progress")


class ProgressOutcome(enum.IntEnum):
    """How a finished episode scores when driving means making progress."""

    TP = 0  # step limit reached uncrashed, with enough progress
    FP = 1  # obstacle collision
    FN = 2  # border collision
    NP = 3  # uncrashed but short of PROGRESS_FRACTION of FORWARD's progress


def f1_of(counts: list[int] | tuple[int, ...]) -> float:
    """``2 TP / (2 TP + every miss)`` with ``counts[0]`` the TP; 0.0 before any count."""
    denom = 2 * counts[0] + sum(counts[1:])
    return 2.0 * counts[0] / denom if denom else 0.0


def progress_outcome(
    collision: int | Collision, steps: int, progress_m: float, forward_step_m: float
) -> ProgressOutcome:
    """The progress reading of a finished episode.

    ``forward_step_m`` [m] is FORWARD's progress per step along a lane
    (``ego_speed_mps * control_period_s``); an uncrashed episode needs
    ``progress_m >= PROGRESS_FRACTION * forward_step_m * steps``.
    """
    outcome = outcome_of(collision)
    if outcome != Outcome.TP:
        return ProgressOutcome(int(outcome))
    if progress_m >= PROGRESS_FRACTION * forward_step_m * steps:
        return ProgressOutcome.TP
    return ProgressOutcome.NP


class F1Tracker:
    """Cumulative and trailing-window counts of one reading's classes, in finishing order.

    Class 0 is TP and every other class is a miss (``f1_of``): three classes
    (TP, FP, FN) for the paper's per-episode reading, four (with NP) for the
    progress reading.
    """

    def __init__(
        self,
        window: int = DEFAULT_WINDOW,
        report_at: tuple[int, ...] = TABLE1_ITERATIONS,
        num_classes: int = len(Outcome),
    ) -> None:
        self.window = window
        self.report_at = tuple(sorted(report_at))
        self.counts = [0] * num_classes
        self._recent: collections.deque[int] = collections.deque(maxlen=window)
        self._recent_counts = [0] * num_classes
        #: Cumulative counts at each reached ``report_at`` iteration.
        self.snapshots: dict[int, tuple[int, ...]] = {}

    @property
    def episodes(self) -> int:
        return sum(self.counts)

    def record(self, outcome: int) -> None:
        """Count one finished episode."""
        self.counts[outcome] += 1
        if len(self._recent) == self.window:
            self._recent_counts[self._recent[0]] -= 1
        self._recent.append(int(outcome))
        self._recent_counts[outcome] += 1
        if self.episodes in self.report_at:
            self.snapshots[self.episodes] = tuple(self.counts)

    def f1(self) -> float:
        """Cumulative F1 over every finished episode."""
        return f1_of(self.counts)

    def f1_window(self) -> float:
        """F1 over the last ``window`` finished episodes."""
        return f1_of(self._recent_counts)

    def f1_at(self) -> dict[int, float]:
        """Cumulative F1 at each reached Table 1 iteration."""
        return {n: f1_of(c) for n, c in sorted(self.snapshots.items())}

    def state_dict(self) -> dict[str, Any]:
        """JSON-ready state for checkpoints."""
        return {
            "window": self.window,
            "report_at": list(self.report_at),
            "counts": list(self.counts),
            "recent": list(self._recent),
            "snapshots": {str(k): list(v) for k, v in self.snapshots.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> F1Tracker:
        """Rebuild a tracker saved by ``state_dict``."""
        counts = [int(c) for c in state["counts"]]
        tracker = cls(int(state["window"]), tuple(int(n) for n in state["report_at"]), len(counts))
        tracker.counts = counts
        for o in state["recent"]:
            tracker._recent.append(int(o))
            tracker._recent_counts[int(o)] += 1
        tracker.snapshots = {
            int(k): tuple(int(x) for x in v) for k, v in state["snapshots"].items()
        }
        return tracker


class FrameTracker:
    """The per-frame reading: every env step is one outcome, frames in step then env order."""

    def __init__(self, report_at: tuple[int, ...] = TABLE1_ITERATIONS) -> None:
        self.report_at = tuple(sorted(report_at))
        self.counts = [0, 0, 0]  # TP (no collision), FP (obstacle), FN (border)
        self.snapshots: dict[int, tuple[int, ...]] = {}

    @property
    def frames(self) -> int:
        return sum(self.counts)

    def record_step(self, collision: np.ndarray) -> None:
        """Count one vector step: ``collision`` holds each env's collision code this step."""
        codes = np.asarray(collision, dtype=np.int64)
        start = self.frames
        for n in self.report_at:  # a Table 1 row may fall inside this step
            if start < n <= start + len(codes) and n not in self.snapshots:
                part = np.bincount(codes[: n - start], minlength=3)[:3]
                self.snapshots[n] = tuple(
                    int(c + p) for c, p in zip(self.counts, part, strict=True)
                )
        for k, c in enumerate(np.bincount(codes, minlength=3)[:3]):
            self.counts[k] += int(c)

    def f1(self) -> float:
        return f1_of(self.counts)

    def f1_at(self) -> dict[int, float]:
        return {n: f1_of(c) for n, c in sorted(self.snapshots.items())}

    def state_dict(self) -> dict[str, Any]:
        return {
            "report_at": list(self.report_at),
            "counts": list(self.counts),
            "snapshots": {str(k): list(v) for k, v in self.snapshots.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> FrameTracker:
        tracker = cls(tuple(int(n) for n in state["report_at"]))
        tracker.counts = [int(c) for c in state["counts"]]
        tracker.snapshots = {
            int(k): tuple(int(x) for x in v) for k, v in state["snapshots"].items()
        }
        return tracker


class Readings:
    """All three readings of one run (or one baseline scored like a run)."""

    def __init__(self, forward_step_m: float, window: int = DEFAULT_WINDOW) -> None:
        self.forward_step_m = float(forward_step_m)  # [m] FORWARD's progress per step
        self.episode = F1Tracker(window)
        self.progress = F1Tracker(window, num_classes=len(ProgressOutcome))
        self.frame = FrameTracker()

    @property
    def episodes(self) -> int:
        return self.episode.episodes

    def record_step(self, collision: np.ndarray) -> None:
        """Count one vector step's frames (call it for every training step)."""
        self.frame.record_step(collision)

    def record_episode(
        self, collision: int, steps: int, progress_m: float
    ) -> tuple[Outcome, ProgressOutcome]:
        """Count one finished episode in the per-episode readings; returns its two outcomes."""
        outcome = outcome_of(collision)
        scored = progress_outcome(collision, steps, progress_m, self.forward_step_m)
        self.episode.record(outcome)
        self.progress.record(scored)
        return outcome, scored

    def state_dict(self) -> dict[str, Any]:
        return {
            "forward_step_m": self.forward_step_m,
            "episode": self.episode.state_dict(),
            "progress": self.progress.state_dict(),
            "frame": self.frame.state_dict(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Readings:
        readings = cls(float(state["forward_step_m"]))
        readings.episode = F1Tracker.from_state_dict(state["episode"])
        readings.progress = F1Tracker.from_state_dict(state["progress"])
        readings.frame = FrameTracker.from_state_dict(state["frame"])
        return readings

    def summary(self) -> dict[str, Any]:
        """The JSON object of ``summary.json`` and ``bench paper``: every reading's figures.

        Top-level ``tp``/``fp``/``fn``/``f1``/``f1_window``/``f1_at``/``tp_fp_fn_at``
        are the per-episode reading; ``progress`` and ``frame`` hold the others.
        """
        e, p, f = self.episode, self.progress, self.frame
        return {
            "tp": e.counts[0],
            "fp": e.counts[1],
            "fn": e.counts[2],
            "f1": e.f1(),
            "f1_window": e.f1_window(),
            "window": e.window,
            "f1_at": {str(n): v for n, v in e.f1_at().items()},
            "tp_fp_fn_at": {str(n): list(c) for n, c in sorted(e.snapshots.items())},
            "progress": {
                "tp": p.counts[0],
                "fp": p.counts[1],
                "fn": p.counts[2],
                "np": p.counts[3],
                "f1": p.f1(),
                "f1_window": p.f1_window(),
                "f1_at": {str(n): v for n, v in p.f1_at().items()},
                "tp_fp_fn_np_at": {str(n): list(c) for n, c in sorted(p.snapshots.items())},
                "fraction": PROGRESS_FRACTION,
                "forward_step_m": self.forward_step_m,
            },
            "frame": {
                "frames": f.frames,
                "tp": f.counts[0],
                "fp": f.counts[1],
                "fn": f.counts[2],
                "f1": f.f1(),
                "f1_at": {str(n): v for n, v in f.f1_at().items()},
                "tp_fp_fn_at": {str(n): list(c) for n, c in sorted(f.snapshots.items())},
            },
        }
