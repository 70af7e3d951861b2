"""What an emulator run did: its episodes, frame counts and the JSON summary.

Episodes are classified and scored with :mod:`echodrive.sim.outcomes`, the
module training and evaluation use, so the emulator's ``"TP"``/``"FP"``/``"FN"``
labels and F1 mean exactly what theirs do.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from echodrive.sim.outcomes import Outcome, count_outcomes, f1_score

if TYPE_CHECKING:
    from echodrive.firmware_bridge.device.emulator import DeviceEmulator

__all__ = ["EpisodeRecord", "FrameCounts", "summary_of"]


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode of the emulated world."""

    seed: int
    outcome: Outcome
    steps: int
    distance_m: float  # [m]

    def to_dict(self) -> dict[str, object]:
        return {
            "seed": self.seed,
            "outcome": self.outcome.name,
            "steps": self.steps,
            "distance_m": self.distance_m,
        }


@dataclass
class FrameCounts:
    """What the device's firmware loop sent, received and did (the summary's ``frames``)."""

    sensor_frames_sent: int = 0
    status_frames_sent: int = 0
    commands_received: int = 0  # valid MOTOR_COMMANDs
    commands_applied: int = 0  # obeyed by the rule of device/commands.py
    disarmed_commands: int = 0  # ignored: a non-STOP before the STOP that arms the device
    stale_commands: int = 0  # ignored: a non-STOP answering no current frame
    repeated_commands: int = 0  # ignored: a non-STOP repeating the last applied seq
    heartbeats_received: int = 0
    unexpected_received: int = 0  # valid messages of the device's own direction
    lost_exchanges: int = 0  # lockstep: frames sent but not answered in time
    exchanges_without_host: int = 0  # lockstep: exchanges skipped, no host listening
    world_steps: int = 0
    rx_discarded_after_stall: int = 0  # bytes or CAN frames dropped as RX overflow
    sweep_overruns: int = 0  # realtime: sweeps skipped because the loop fell behind
    readings_clamped: int = 0  # world readings outside the HC-SR04 model
    served_past_budget: bool = False  # the host stayed after the step budget (see emulator.run)


def episodes_block(episodes: list[EpisodeRecord]) -> dict:
    """The summary's episode list and its TP/FP/FN and F1, as training scores them."""
    tp, fp, fn = count_outcomes(e.outcome for e in episodes)
    return {
        "episodes": [e.to_dict() for e in episodes],
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "f1": f1_score(tp, fp, fn),
    }


def summary_of(emu: DeviceEmulator, episodes: list[EpisodeRecord], elapsed_s: float) -> dict:
    """Everything the run did, JSON-ready (the ``--summary`` file of ``echodrive emulate``)."""
    cfg, t = emu.config, emu.transport
    return {
        "announcement": emu.announcement,
        "link_kind": cfg.link_kind.value,
        "mode": cfg.mode.value,
        "seed": cfg.seed,
        "scenario": cfg.scenario,
        "faults": cfg.faults.to_string(),
        **episodes_block(episodes),
        "frames": {
            **dataclasses.asdict(emu.counts),
            "messages_sent": t.messages_sent,
            "messages_received": t.messages_received,
            "messages_dropped_no_host": t.messages_dropped_no_host,
            "host_arrivals": t.host_arrivals,
            "units_dropped_full": t.units_dropped_full,
        },
        "bad_frames_received": t.rx_stats(),
        "rx_errors": t.rx_counters().to_dict(),
        "faults_injected": emu.injector.counters.as_dict(),
        "watchdog": {
            "trips": [trip.to_dict() for trip in emu.watchdog.trips],
            "trip_count": len(emu.watchdog.trips),
            "state": emu.watchdog.state.name,
        },
        "held_readings": {
            "max_held_sweeps": emu.held.max_held_sweeps,
            "held": emu.held.held_readings,
            "timeouts": emu.held.timeouts,
        },
        "drive_model": {
            "wheel_speed_max_mps": emu.drive.wheel_speed_max_mps,
            "track_m": emu.drive.track_m,
        },
        "elapsed_s": round(elapsed_s, 6),
    }
