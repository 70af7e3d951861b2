"""The safety rules: the sensor watchdog and reconnecting a lost port with backoff.

First the loop with a scripted fake link, then :class:`Watchdog` and
:class:`Reconnector` on their own with a hand-driven clock.
"""

from __future__ import annotations

import numpy as np
import pytest
from runtime_fakes import FAST, FakePort, frame, run_loop

from echodrive.deploy.runtime import RunLimits, StopReason
from echodrive.deploy.safety import Reconnect, Reconnector, Watchdog, WatchdogTrip
from echodrive.errors import LinkError
from echodrive.firmware_bridge.messages import SensorStatus
from echodrive.layout import Action


def test_watchdog_stops_after_silence_and_resumes_when_frames_return():
    port = FakePort([frame(1), frame(2), ("silence", 0.2), frame(3), frame(4)])
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=4))
    trips = loop.watchdog.trips
    assert len(trips) == 1
    assert trips[0].silent_s >= FAST.watchdog_timeout_s
    assert not trips[0].link_down
    assert trips[0].stopped_s is not None and trips[0].stopped_s > 0.1
    # STOP answering the last good frame came between frame 2's and frame 3's commands.
    seqs = [(c.action, c.answers_seq) for c in port.commands()]
    i2 = seqs.index((Action.FORWARD, 2))
    i3 = seqs.index((Action.FORWARD, 3))
    assert (Action.STOP, 2) in seqs[i2 + 1 : i3]
    t_stop = next(t for t, m in port.sent[i2 + 1 :] if m.action == Action.STOP)
    assert t_stop - port.sent[i2][0] >= FAST.watchdog_timeout_s


def test_frames_that_keep_arriving_invalid_still_trip_the_watchdog():
    stuck = (0, 0, 0, int(SensorStatus.STUCK), 0, 0, 0)
    script = [frame(1)]
    for seq in range(2, 32):
        script += [("silence", 0.005), frame(seq, status=stuck)]
    port = FakePort([*script, frame(32)])
    loop, _, policy = run_loop(port, limits=RunLimits(max_steps=2))
    assert loop.stats.frames_faulted == 30
    assert len(policy.seen) == 2
    (trip,) = loop.watchdog.trips
    assert trip.silent_s >= FAST.watchdog_timeout_s
    assert Action.STOP in [c.action for c in port.commands()[1:-1]]


def test_no_watchdog_trip_before_the_first_frame():
    port = FakePort([("silence", 0.15), frame(1)])
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=1))
    assert loop.watchdog.trips == []


def test_lost_port_is_reopened_with_doubling_backoff_and_driving_resumes():
    port = FakePort([frame(1), ("lost",)], [frame(7), frame(8)], fail_opens=4)
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=3))
    assert [ok for _, ok in port.opens] == [True, False, False, False, False, True]
    gaps = np.diff([t for t, _ in port.opens[1:]])
    # Delays 0.01, 0.02, 0.04, 0.04 (capped) before attempts 2..5.
    assert gaps[0] >= 0.018 and gaps[1] >= 0.038 and gaps[2] >= 0.038 and gaps[3] >= 0.038
    (rec,) = loop.reconnector.history
    assert rec.attempts == 5 and rec.duration_s is not None and "vanished" in rec.reason
    assert port.links[0].closed
    assert [c.answers_seq for c in port.commands() if c.action != Action.STOP] == [1, 7, 8]
    assert loop.stats.frames_lost == 0  # a re-opened device may restart its sequence
    assert len(loop.watchdog.trips) == 1 and loop.watchdog.trips[0].link_down
    assert loop.summary(StopReason.MAX_STEPS)["crc_errors"] == 4  # both links' counters


class Events:
    """An event sink that keeps what it was told."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, dict]] = []

    def __call__(self, kind: str, **fields) -> None:
        self.seen.append((kind, fields))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.seen]


def test_watchdog_trips_once_repeats_stop_each_timeout_and_clears_on_a_valid_frame():
    events = Events()
    dog = Watchdog(0.2, events)
    assert not dog.stop_due(10.0, link_down=False)  # never driven: nothing to stop
    dog.valid_frame(1.0)
    assert dog.recv_timeout_s(1.05, poll_s=0.05) == pytest.approx(0.05)
    assert dog.recv_timeout_s(1.19, poll_s=0.05) == pytest.approx(0.01)
    assert dog.recv_timeout_s(1.5, poll_s=0.05) == 0.001  # past the deadline: still waits 1 ms
    assert not dog.stop_due(1.1, link_down=False)
    assert dog.stop_due(1.25, link_down=False)  # tripped: STOP now ...
    assert not dog.stop_due(1.3, link_down=False)
    assert dog.stop_due(1.45, link_down=False)  # ... and again one timeout later
    assert dog.trips == [WatchdogTrip(at_s=1.25, silent_s=pytest.approx(0.25), link_down=False)]
    dog.valid_frame(2.0)
    assert dog.active is None
    assert dog.trips[0].stopped_s == pytest.approx(0.75)
    assert events.kinds() == ["watchdog_trip", "watchdog_clear"]


def test_watchdog_with_the_link_down_records_the_trip_but_wants_no_stop():
    dog = Watchdog(0.2, Events())
    dog.valid_frame(0.0)
    assert not dog.stop_due(0.5, link_down=True)
    (trip,) = dog.trips
    assert trip.link_down and trip.stopped_s is None


def test_reconnector_doubles_its_backoff_up_to_the_maximum():
    opened = []

    def open_link(url):
        if len(opened) < 4:
            opened.append(None)
            raise LinkError(f"{url}: gone")
        opened.append(url)
        return "link"

    clock = [0.0]
    events = Events()
    rec = Reconnector("fake:", open_link, FAST, events)
    rec.lost(0.0, "cable pulled")
    waits = []
    while True:
        waits.append(round(rec.wait_s(clock[0]), 6))
        link = rec.attempt(lambda: clock[0])
        if link is not None:
            break
    assert waits == [0.01, 0.02, 0.04, 0.04, 0.04]  # doubling, capped at the maximum
    (history,) = rec.history
    assert history == Reconnect(lost_at_s=0.0, reason="cable pulled", attempts=5, duration_s=0.0)
    assert events.kinds() == ["link_lost", "reconnected"]
