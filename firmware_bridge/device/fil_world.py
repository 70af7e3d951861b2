"""The real firmware as the device: simavr runs it, the simulator is its world.

:class:`FirmwareDevice` is what ``echodrive emulate --device firmware`` runs.
It builds the firmware and ``fil_harness`` (:mod:`.fil_build`), starts the
harness (:mod:`.fil`), announces the harness's pty, and plays the world the
Python emulator plays: the same ``UrbanEnv``, the same drive model, the same
episode seeds. Each control period it gives the harness the seven ranges of
the world's state (the HC-SR04s answer the firmware's triggers with them),
lets the AVR run 0.1 s while the host on the pty answers the firmware's
sweep, reads the duties back from the motor pins and steps the world with
them. The firmware's PWM makes every whole permille exactly (2000 steps per
cycle), so the read-back is rounded to whole permille, the protocol's unit.

Lockstep (default) freezes the AVR after each sweep until the host answered
(or the reply timeout passed), so a run is the same cycle for cycle. With
``--mode realtime`` the AVR runs at wall-clock pace and the world follows.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from echodrive.firmware_bridge.codec.serial_codec import frame_bytes
from echodrive.firmware_bridge.device.config import EmulatorConfig, Mode
from echodrive.firmware_bridge.device.fil import (
    ABSENT_MM,
    NO_ECHO_MM,
    STATUS_FIELDS,
    Command,
    DeviceFrame,
    FilHarness,
    Lost,
    Motion,
    Period,
    Presence,
    Rejected,
    Reset,
)
from echodrive.firmware_bridge.device.fil_build import FilBuild, build
from echodrive.firmware_bridge.device.plant import sweep_from_obs
from echodrive.firmware_bridge.device.report import episodes_block
from echodrive.firmware_bridge.device.world import DeviceWorld
from echodrive.firmware_bridge.fields import NO_ECHO_BIT
from echodrive.firmware_bridge.messages import MsgType, WatchdogState
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, UART_BITS_PER_BYTE
from echodrive.layout import Action

__all__ = ["FirmwareDevice", "world_ranges"]

log = logging.getLogger(__name__)

#: [bit/s] the firmware's default build, exact at 16 MHz (UBRR 7 with U2X)
UART_BAUD = DEFAULT_BAUD
_US_PER_BYTE = UART_BITS_PER_BYTE * 1_000_000 / UART_BAUD  # [us]
COMMAND_WIRE_US = frame_bytes(MsgType.MOTOR_COMMAND) * _US_PER_BYTE  # [us] a MOTOR_COMMAND
STATUS_WIRE_US = frame_bytes(MsgType.DEVICE_STATUS) * _US_PER_BYTE  # [us] a DEVICE_STATUS
HOST_POLL_MS = 200  # [ms] waiting for a host, the stop request is looked at this often
LEAVE_TIMEOUT_MS = 1_000  # [ms] budget spent: a host still there this long is not done
#: ``enum ed_reject`` (firmware/src/codec.h) -> the counters serial and CAN share
#: (``codec/counters.py``): framing 2, CRC 3, the rest "other", unknown motions (8) also
#: under their own name.
_REJECT_NAMES = {2: ("framing_errors",), 3: ("crc_errors",), 8: ("other_errors", "unknown_motions")}


def world_ranges(obs: np.ndarray) -> list[int]:
    """The world's readings [m] as the harness's seven ranges [mm].

    The device's own sensor model (:func:`.plant.sweep_from_obs`) decides; a
    no-echo becomes the module's 38 ms timeout pulse, a reading no module
    could give (NaN) a module that does not answer.
    """
    ranges, status, _ = sweep_from_obs(obs)
    out = []
    for mm, bits in zip(ranges, status, strict=True):
        if bits & ~NO_ECHO_BIT:
            out.append(ABSENT_MM)
        elif bits:
            out.append(NO_ECHO_MM)
        else:
            out.append(mm)
    return out


@dataclass
class _Counts:
    """What crossed the firmware's UART, from the harness's records."""

    sensor_frames_sent: int = 0  # heard by a host
    sensor_frames_unheard: int = 0  # sent while no host could hear them
    status_frames_sent: int = 0
    commands_received: int = 0  # valid MOTOR_COMMANDs into the UART
    heartbeats_received: int = 0
    lost_exchanges: int = 0
    world_steps: int = 0
    avr_resets: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    frames_rejected: int = 0


class FirmwareDevice:
    """The firmware on simavr in the simulated world (see the module docstring).

    Args:
        config: The run's settings (``device`` firmware: serial, no faults).
        fil_build: A ready build; default: build (or reuse) in the cache.
    """

    def __init__(self, config: EmulatorConfig, fil_build: FilBuild | None = None) -> None:
        self.config = config
        self.world = DeviceWorld(config)
        self.drive = self.world.drive
        try:
            self.build = fil_build or build()
            lockstep = config.mode is Mode.LOCKSTEP
            self.harness = FilHarness(
                self.build.harness, self.build.elf, mode="lockstep" if lockstep else "free",
                reply_timeout_ms=round(config.reply_timeout_s * 1000),
                pace=0.0 if lockstep else 1.0, link=config.port,
            )  # fmt: skip
        except BaseException:
            self.world.close()
            raise
        self.counts = _Counts()
        #: (status frame [us], last command [us], sensor frames, the pins can show the stop)
        self._trips: list[tuple[int, float | None, int, bool]] = []
        self._last_command_stops = True
        self.finished = self.world.finished
        self._stop = threading.Event()
        self._seen = 0  # harness records accounted for
        self._status: tuple[int, ...] = ()
        self._last_command_us: float | None = None
        self._t0 = time.monotonic()
        self._closed = False
        self.served_past_budget = False  # the host stayed after the step budget

    @property
    def announcement(self) -> str:
        """The first stdout line of ``echodrive emulate``: the harness's pty."""
        return self.harness.announcement.line

    # -- the loop ----------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> dict:
        """Serve until ``stop`` is set or the step or episode budget is spent."""
        stop = stop or self._stop
        self._t0 = time.monotonic()
        log.info("firmware device: %s, %s mode, seed %d, %s", self.announcement,
                 self.config.mode.value, self.config.seed, self.build.elf)  # fmt: skip
        while not stop.is_set() and not self.harness.wait_for_host(HOST_POLL_MS):
            pass
        if self.config.mode is not Mode.LOCKSTEP:
            self.harness.set_world(world_ranges(self.world.obs))
        while True:
            self._serve(stop)
            if stop.is_set() or not self.world.steps_spent:
                break
            # Budget spent: the host's exit STOP reaches the firmware as it leaves.
            self.harness.quiesce(LEAVE_TIMEOUT_MS)
            presence = self.harness.of(Presence)
            if not (presence and presence[-1].hears):
                break
            log.info("step budget spent but the host stays: serving on past it")
            self.served_past_budget = True
            self.world.drop_step_budget()
        self._account()
        return self.summary()

    def _serve(self, stop: threading.Event) -> None:
        """Control periods until ``stop`` or a budget is spent."""
        while not (stop.is_set() or self.finished.is_set()):
            if self.config.mode is Mode.LOCKSTEP:
                period = self.harness.step(world_ranges(self.world.obs))
            else:  # the AVR runs at wall-clock pace: take its next period end
                period = self.harness.pump(lambda r: type(r) is Period)
            self._account()
            self._step_world(period)
            if self.config.mode is not Mode.LOCKSTEP:
                self.harness.set_world(world_ranges(self.world.obs))

    def _step_world(self, period: Period) -> None:
        """One period of the world at the duties read back from the motor pins."""
        self.world.step(round(period.left), round(period.right))  # whole permille: see above
        self.counts.world_steps = self.world.steps

    def _account(self) -> None:
        """Fold the harness's new records into the counts."""
        records = self.harness.records
        for record in records[self._seen :]:
            kind = type(record)
            if kind is DeviceFrame:
                self._device_frame(record)
            elif kind is Command:
                if record.type == MsgType.MOTOR_COMMAND:
                    action, _, left, right = record.fields
                    self.counts.commands_received += 1
                    self._last_command_us = record.t_us + COMMAND_WIRE_US
                    self._last_command_stops = action == Action.STOP or left == right == 0
                elif record.type == MsgType.HEARTBEAT:
                    self.counts.heartbeats_received += 1
            elif kind is Rejected:
                self.counts.frames_rejected += 1
                for name in _REJECT_NAMES.get(record.reason, ("other_errors",)):
                    self.counts.rejected[name] = self.counts.rejected.get(name, 0) + 1
            elif kind is Lost:
                self.counts.lost_exchanges += 1
            elif kind is Reset:
                self.counts.avr_resets += 1
        self._seen = len(records)

    def _device_frame(self, frame: DeviceFrame) -> None:
        c = self.counts
        if frame.type == MsgType.SENSOR_RANGES:
            if frame.heard:
                c.sensor_frames_sent += 1
            else:
                c.sensor_frames_unheard += 1
        elif frame.type == MsgType.DEVICE_STATUS:
            c.status_frames_sent += frame.heard
            was = self._status[0] if self._status else int(WatchdogState.ARMED)
            if frame.status[0] == WatchdogState.TRIPPED and was != WatchdogState.TRIPPED:
                pins = not self._last_command_stops  # else the motors already stood
                self._trips.append((frame.t_us, self._last_command_us, c.sensor_frames_sent, pins))
            self._status = frame.status

    def trips(self) -> list[dict]:
        """Each motor-watchdog trip the firmware reported, timed on the motor pins.

        ``at_s`` is the AVR time [s] the pins went to 0/0 and ``latency_s`` that
        time minus the arrival of the last valid MOTOR_COMMAND (its delimiter in
        the UART). If the motors were already at 0/0 (the last command was a
        STOP) the pins show nothing: the trip is then timed by its status frame,
        less that frame's wire time (``"seen_on": "status"``; it may have waited
        up to one sensor frame behind the UART, 2.7 ms).
        """
        stops = [m.t_us for m in self.harness.of(Motion) if m.left == 0 and m.right == 0]
        out = []
        for status_us, command_us, frame, visible in self._trips:
            after = command_us if command_us is not None else 0
            pins = [t for t in stops if after <= t <= status_us] if visible else []
            stop_us = pins[0] if pins else status_us - STATUS_WIRE_US
            latency = None if command_us is None else round((stop_us - command_us) / 1e6, 6)
            out.append({"at_s": round(stop_us / 1e6, 6), "frame": frame, "latency_s": latency,
                        "seen_on": "pins" if pins else "status"})  # fmt: skip
        return out

    # -- report -------------------------------------------------------------------------

    def summary(self) -> dict:
        """The run as JSON, with the keys of the emulator's summary that ``echodrive hil`` reads."""
        episodes = self.world.episodes
        c = self.counts
        status = dict(zip(STATUS_FIELDS, self._status, strict=True)) if self._status else None
        return {
            "announcement": self.announcement,
            "device": "firmware",
            "link_kind": "serial",
            "mode": self.config.mode.value,
            "seed": self.config.seed,
            "scenario": self.config.scenario,
            "faults": "",
            **episodes_block(episodes),
            "frames": {
                "sensor_frames_sent": c.sensor_frames_sent,
                "sensor_frames_unheard": c.sensor_frames_unheard,
                "status_frames_sent": c.status_frames_sent,
                "commands_received": c.commands_received,
                "heartbeats_received": c.heartbeats_received,
                "lost_exchanges": c.lost_exchanges,
                "world_steps": c.world_steps,
                "avr_resets": c.avr_resets,
                "served_past_budget": self.served_past_budget,
            },
            "rx_errors": {**c.rejected, "frames_rejected": c.frames_rejected},
            "faults_injected": {},
            "watchdog": {
                "trips": self.trips(),
                "trip_count": len(self._trips),
                "state": WatchdogState(self._status[0]).name if self._status else "ARMED",
            },
            "firmware": {
                "elf": str(self.build.elf),
                "avr_time_s": self.harness.periods[-1].t_us / 1e6 if self.harness.periods else 0.0,
                "last_status": status,
            },
            "drive_model": {
                "wheel_speed_max_mps": self.drive.wheel_speed_max_mps,
                "track_m": self.drive.track_m,
            },
            "elapsed_s": round(time.monotonic() - self._t0, 6),
        }

    # -- lifecycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Stop the harness and close the world; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self.harness.close()
        self.world.close()

    def __enter__(self) -> FirmwareDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
