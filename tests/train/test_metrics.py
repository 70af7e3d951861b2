"""F1 bookkeeping on scripted episode sequences (paper, Table 1 definitions)."""

from __future__ import annotations

import numpy as np
import pytest

from echodrive.errors import ModelFormatError
from echodrive.sim.outcomes import Collision, Outcome
from echodrive.train.metrics import (
    F1Tracker,
    FrameTracker,
    ProgressOutcome,
    Readings,
    progress_outcome,
)
from echodrive.train.metrics_csv import (
    METRICS_COLUMNS,
    EpisodeRecord,
    append_metrics,
    read_metrics,
    truncate_metrics,
)

#: FORWARD's progress per step in the default world: 10 km/h for 0.1 s.
STEP_M = 10.0 / 3.6 * 0.1


def test_tracker_counts_a_scripted_sequence_cumulatively_and_in_a_window():
    script = [Outcome.FP] * 3 + [Outcome.FN] * 2 + [Outcome.TP] * 5
    tracker = F1Tracker(window=4, report_at=(5, 10))
    for o in script:
        tracker.record(o)
    assert tracker.counts == [5, 3, 2]
    assert tracker.episodes == 10
    assert tracker.f1() == pytest.approx(10 / 15)
    assert tracker.f1_window() == 1.0  # last four are all TP
    assert tracker.snapshots == {5: (0, 3, 2), 10: (5, 3, 2)}
    assert tracker.f1_at() == {5: 0.0, 10: pytest.approx(10 / 15)}


def test_tracker_state_round_trip_continues_identically():
    a = F1Tracker(window=3, report_at=(2, 6))
    seq = [Outcome.TP, Outcome.FP, Outcome.TP, Outcome.FN, Outcome.TP, Outcome.TP]
    for o in seq[:4]:
        a.record(o)
    b = F1Tracker.from_state_dict(a.state_dict())
    for o in seq[4:]:
        a.record(o)
        b.record(o)
    assert (b.counts, b.f1_window(), b.snapshots) == (a.counts, a.f1_window(), a.snapshots)


def test_progress_reading_asks_for_half_of_forwards_progress():
    # 1,000 uncrashed steps need 0.5 * 1000 * STEP_M = 138.9 m of progress.
    assert progress_outcome(0, 1000, 139.0, STEP_M) == ProgressOutcome.TP
    assert progress_outcome(0, 1000, 138.8, STEP_M) == ProgressOutcome.NP
    assert progress_outcome(0, 1000, 0.0, STEP_M) == ProgressOutcome.NP  # parked
    assert progress_outcome(0, 1000, -200.0, STEP_M) == ProgressOutcome.NP  # wrong way
    # A crash is FP or FN whatever the progress.
    assert progress_outcome(Collision.OBSTACLE, 300, 80.0, STEP_M) == ProgressOutcome.FP
    assert progress_outcome(Collision.BORDER, 40, 11.0, STEP_M) == ProgressOutcome.FN


def test_readings_of_a_scripted_run_in_all_three_readings():
    """Two envs for five vector steps; frames in step then env order."""
    readings = Readings(STEP_M)
    readings.frame = FrameTracker(report_at=(3, 6, 10))
    steps = [  # collision code per env, and the episodes that end there
        ([0, 0], []),
        ([0, 1], [(1, Collision.OBSTACLE, 2, 0.5)]),  # env 1 hits a vehicle
        ([0, 0], []),
        ([2, 0], [(0, Collision.BORDER, 4, 1.1)]),  # env 0 hits a border
        ([0, 0], [(1, Collision.NONE, 3, 0.0)]),  # env 1 parks to the step limit
    ]
    for codes, ended in steps:
        readings.record_step(np.array(codes, dtype=np.int8))
        for _env, collision, n, progress in ended:
            readings.record_episode(int(collision), n, progress)
    # Per-frame: 10 frames, one obstacle and one border collision.
    assert readings.frame.counts == [8, 1, 1]
    assert readings.frame.frames == 10
    assert readings.frame.snapshots == {3: (3, 0, 0), 6: (5, 1, 0), 10: (8, 1, 1)}
    assert readings.frame.f1() == pytest.approx(16 / 18)
    # Per-episode (the paper's): the parked car is TP.
    assert readings.episode.counts == [1, 1, 1]
    assert readings.episode.f1() == pytest.approx(2 / 4)
    # With progress: the parked car is NP, so nothing is TP.
    assert readings.progress.counts == [0, 1, 1, 1]
    assert readings.progress.f1() == 0.0
    # Table 1's TP + FP + FN (+ NP) is the iteration count in every reading.
    assert sum(readings.episode.counts) == sum(readings.progress.counts) == 3
    restored = Readings.from_state_dict(readings.state_dict())
    assert restored.summary() == readings.summary()


def test_a_frame_snapshot_inside_a_vector_step_counts_only_the_frames_before_it():
    tracker = FrameTracker(report_at=(5,))
    tracker.record_step(np.array([0, 0, 0], dtype=np.int8))
    tracker.record_step(np.array([0, 1, 2], dtype=np.int8))  # frames 4, 5, 6
    assert tracker.snapshots == {5: (4, 1, 0)}
    assert tracker.counts == [4, 1, 1]


def _rec(i: int) -> EpisodeRecord:
    return EpisodeRecord(
        i, Outcome.TP, i, 0, 0, 1.0, 1.0, 1000, 277.8, 5000.0, 0.1, None,
        270.0, ProgressOutcome.TP, 0, 1.0, 1.0, 1000 * i, 1.0,
    )  # fmt: skip


def test_truncate_metrics_drops_rows_after_the_checkpoint_and_a_torn_line(tmp_path):
    path = tmp_path / "metrics.csv"
    append_metrics(path, [_rec(i) for i in range(1, 8)])
    with open(path, "a", encoding="utf-8") as f:
        f.write("8,TP,8,0")  # a SIGKILL mid-write
    truncate_metrics(path, 5)
    rows = read_metrics(path)
    assert [int(r["episode"]) for r in rows] == [1, 2, 3, 4, 5]
    append_metrics(path, [_rec(6)])
    assert [int(r["episode"]) for r in read_metrics(path)] == [1, 2, 3, 4, 5, 6]


def test_truncate_metrics_refuses_a_file_shorter_than_the_checkpoint(tmp_path):
    path = tmp_path / "metrics.csv"
    append_metrics(path, [_rec(i) for i in range(1, 4)])
    before = path.read_bytes()
    with pytest.raises(ModelFormatError, match=r"metrics\.csv"):
        truncate_metrics(path, 5)
    assert path.read_bytes() == before


def test_metrics_header_is_stable():
    assert METRICS_COLUMNS[:7] == ("episode", "outcome", "tp", "fp", "fn", "f1", "f1_window")
