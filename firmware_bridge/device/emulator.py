"""The device emulator: the car's microcontroller, its motors and sensors, in the simulated world.

It speaks the wire protocol exactly as firmware would (see docs/emulator.md):
it sends SENSOR_RANGES sweeps and DEVICE_STATUS, obeys MOTOR_COMMAND, and
stops the motors by itself when commands stop coming (device watchdog).

- ``lockstep``: one sensor frame per command. After sending frame k the
  device waits up to ``reply_timeout_s`` for the MOTOR_COMMAND answering k;
  only then does the world step. A miss re-sends a fresh frame of the same
  world state with the next seq; ``watchdog_frames`` misses in a row stop
  the motors. Deterministic for a seed, as fast as the link allows. With a
  step budget (``steps``) the device sends no sweep after the last step and
  waits for the host to close the port, obeying its exit STOP.
- ``realtime``: the world steps every ``CONTROL_PERIOD_S`` on the wall clock,
  one HC-SR04 sweep per period (:data:`~.plant.FIRING_GROUPS`), wire time paced at
  the baud rate, and the watchdog stops the motors 250 ms after the last
  valid command.

Which commands are obeyed is the protocol's rule (:mod:`.commands`): STOP
always (the first one arms the device, DISARMED from its start), other
motions only when armed, answering a current frame and not repeating the
previous command's seq. A ping the fault injector makes miss is held or
times out as in the firmware (:mod:`.echo_hold`). The world's kernels are compiled before
the port is opened, so the device can serve from the moment it announces.

Episode ``i`` resets the world with seed ``seed + i``, the rule of
``echodrive evaluate --seeds``, so without faults a lockstep run reproduces
pure simulation of the same policy on the same seeds.
"""

from __future__ import annotations

import logging
import threading
import time

from echodrive.firmware_bridge.device.announce import Announcement
from echodrive.firmware_bridge.device.commands import MAX_ANSWER_AGE, CommandFilter, Verdict
from echodrive.firmware_bridge.device.config import FIRMWARE_VERSION, EmulatorConfig, Mode
from echodrive.firmware_bridge.device.echo_hold import HeldReadings
from echodrive.firmware_bridge.device.faults import FaultInjector
from echodrive.firmware_bridge.device.plant import sweep_from_obs
from echodrive.firmware_bridge.device.report import FrameCounts, summary_of
from echodrive.firmware_bridge.device.transport import DeviceTransport, make_transport
from echodrive.firmware_bridge.device.watchdog import MotorWatchdog
from echodrive.firmware_bridge.device.world import DeviceWorld
from echodrive.firmware_bridge.fields import SEQ_MODULO, U8_MAX, U16_MAX, U32_MAX
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    FaultFlags,
    Heartbeat,
    MotorCommand,
    ResetCause,
    SensorFrame,
    WatchdogState,
)
from echodrive.sim import CONTROL_PERIOD_S

__all__ = ["LINGER_S", "DeviceEmulator"]

#: [s] budget spent, a host still there this long has not finished its cycles;
#: the runtime closes the port within milliseconds of its last one.
LINGER_S = 1.0

log = logging.getLogger(__name__)


class DeviceEmulator:
    """The emulated microcontroller; run it with :meth:`run` or in a thread with :meth:`start`.

    The transport (pty, slcan pty or virtual bus) is opened in the
    constructor, so :attr:`announcement` and :attr:`path` are valid before
    the loop starts and a host can connect at once.

    Args:
        config: Run settings.
        transport: A ready device-side transport (tests); default: from ``config``.
    """

    def __init__(self, config: EmulatorConfig, transport: DeviceTransport | None = None) -> None:
        self.config = config
        self.injector = FaultInjector(config.faults, config.seed)
        self.world = DeviceWorld(config, "human" if config.render else None)
        self.drive = self.world.drive
        self.transport = transport or make_transport(config, self.injector)
        self.watchdog = MotorWatchdog()
        self.held = HeldReadings()
        lockstep = config.mode is Mode.LOCKSTEP
        self.commands = CommandFilter(0 if lockstep else MAX_ANSWER_AGE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.finished = self.world.finished  # set when the episode or step budget is spent
        self._duty = (0, 0)  # (left, right) [permille] the motors run at
        self._sensor_seq = 0  # seq of the next SENSOR_RANGES
        self._status_seq = 0  # seq of the next DEVICE_STATUS
        self.counts = FrameCounts()
        self._flags = FaultFlags.NONE
        self._t0 = time.monotonic()
        self._down_until: float | None = None  # [monotonic s] port returns then
        self._stall_done = self._disconnect_done = False
        self._next_sweep_s: float | None = None  # [monotonic s] realtime schedule
        self._next_status_s = 0.0  # [monotonic s]
        self._greeted = 0  # host arrivals already greeted with a DEVICE_STATUS
        self._closed = False

    # -- identity ----------------------------------------------------------------

    @property
    def path(self) -> str | None:
        """The stable path the host opens (``/tmp/echodrive-emu-*/ttyEMU0``), or the channel."""
        return self.transport.path

    @property
    def announcement(self) -> str:
        """The first stdout line of ``echodrive emulate`` (see :mod:`.announce`)."""
        return Announcement(self.transport.kind, str(self.transport.path)).line

    # -- lifecycle ------------------------------------------------------------------

    def start(self) -> DeviceEmulator:
        """Run the loop in a daemon thread; :meth:`stop` ends it."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._thread = threading.Thread(
            target=self._run_in_thread, name="device-emulator", daemon=True
        )
        self._thread.start()
        return self

    def _run_in_thread(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # reported by stop()
            self._error = exc
            log.exception("device emulator failed")

    def stop(self, timeout_s: float = 5.0) -> dict:
        """Stop the loop, wait for the thread, close the port; return :meth:`summary`."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.close()
        if self._error is not None:
            raise self._error
        return self.summary()

    def close(self) -> None:
        """Close the port and the world; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self.transport.close()
        self.world.close()

    def __enter__(self) -> DeviceEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, stop: threading.Event | None = None) -> dict:
        """Serve until ``stop`` (or :meth:`stop`) is set or the episode budget is spent."""
        stop = stop or self._stop
        self._t0 = time.monotonic()
        loop = self._lockstep_tick if self.config.mode is Mode.LOCKSTEP else self._realtime_loop
        log.info("device emulator: %s, %s mode, seed %d", self.announcement, self.config.mode.value,
                 self.config.seed)  # fmt: skip
        self._send_status()
        while True:
            while not (stop.is_set() or self._stop.is_set() or self.finished.is_set()):
                self._timed_faults(stop)
                self._greet_new_host()
                loop(stop)
            if not self.world.steps_spent or self._linger(stop):
                break
            # The host is still there: its watchdog's STOPs, answering the
            # pending frame, stepped the world for cycles it never counted.
            log.info("step budget spent but the host stays: serving on past it")
            self.counts.served_past_budget = True
            self.world.drop_step_budget()
        self.transport.flush(timeout_s=0.5)
        return self.summary()

    def _linger(self, stop: threading.Event) -> bool:
        """Step budget spent: no more sweeps; obey the host (its exit STOP) until it
        leaves, True; False if it is still there after LINGER_S."""
        deadline = time.monotonic() + LINGER_S
        while not (stop.is_set() or self._stop.is_set()):
            for command in self._handle(self.transport.poll(0.05)):
                self._obey(command, time.monotonic())
            if not (self.transport.connected and self.transport.host_present()):
                return True
            if time.monotonic() > deadline:
                return False
        return True

    # -- world --------------------------------------------------------------------------

    def _step_world(self) -> None:
        self.world.step(*self._duty)
        self.counts.world_steps = self.world.steps

    # -- the wire ------------------------------------------------------------------------

    def _elapsed(self) -> float:
        return time.monotonic() - self._t0

    def _device_time_us(self) -> int:
        if self.config.mode is Mode.LOCKSTEP:  # simulated time: deterministic
            seconds = self.counts.world_steps * CONTROL_PERIOD_S
        else:
            seconds = self._elapsed()
        return round(seconds * 1e6) & U32_MAX

    def _send_sweep(self) -> int | None:
        """Send the current world state as one SENSOR_RANGES frame; its seq, or None if no
        host could receive it."""
        if not (self.transport.connected and self.transport.host_present()):
            # Nobody to hear it: no fault draws either, so what the host sees
            # is exactly what the counters say.
            self.transport.messages_dropped_no_host += 1
            return None
        ranges, status, clamped = sweep_from_obs(self.world.obs)
        if clamped:
            if not self.counts.readings_clamped:
                log.warning("world reading outside the HC-SR04 model: %s (clamped)", self.world.obs)
            self.counts.readings_clamped += clamped
        if self.injector.spec.sensors_faulty:
            sent = self.counts.sensor_frames_sent
            self.injector.corrupt_readings(ranges, status, self._elapsed(), sent)
        self.held.apply(ranges, status, self.injector.missed_pings())
        seq = self._sensor_seq
        frame = SensorFrame(tuple(ranges), tuple(status), self._device_time_us(), seq)
        if not self.transport.send(frame):
            return None
        self._sensor_seq = (seq + 1) % SEQ_MODULO
        self.commands.sent(seq)
        self.counts.sensor_frames_sent += 1
        lockstep = self.config.mode is Mode.LOCKSTEP
        if lockstep and self.counts.sensor_frames_sent % self.config.status_every_frames == 0:
            self._send_status()
        return seq

    def _send_status(self) -> None:
        flags = self._flags
        if self.watchdog.state is WatchdogState.TRIPPED:
            flags |= FaultFlags.WATCHDOG_TRIPPED
        rx = self.transport.rx_counters()
        status = DeviceStatus(
            firmware_version=FIRMWARE_VERSION,
            fault_flags=int(flags),
            watchdog=int(self.watchdog.state),
            crc_errors=min(rx.crc_errors, U16_MAX),
            framing_errors=min(rx.frames_rejected - rx.crc_errors - rx.unknown_motions, U16_MAX),
            commands_received=self.counts.commands_received & U32_MAX,
            reset_cause=int(ResetCause.POWER_ON),  # the emulator starts as from power-up
            max_held_sweeps=self.held.max_held_sweeps,
            unknown_motions=min(rx.unknown_motions, U8_MAX),
            seq=self._status_seq,
        )
        if self.transport.send(status):
            self._status_seq = (self._status_seq + 1) % SEQ_MODULO
            self.counts.status_frames_sent += 1
            self._flags = FaultFlags.NONE  # latched flags are reported once

    def _greet_new_host(self) -> None:
        """A host just opened the port: tell it who we are (firmware, watchdog) first."""
        arrivals = self.transport.host_arrivals
        if arrivals != self._greeted and self.transport.host_present():
            self._greeted = arrivals
            self._send_status()

    def _handle(self, messages: list) -> list[MotorCommand]:
        """Count host messages; return the valid motor commands among them."""
        commands = []
        for m in messages:
            if type(m) is MotorCommand:
                self.counts.commands_received += 1
                commands.append(m)
            elif type(m) is Heartbeat:
                self.counts.heartbeats_received += 1
            else:
                self.counts.unexpected_received += 1
        return commands

    def _obey(self, command: MotorCommand, now: float) -> bool:
        """Apply ``command`` if the protocol's rule says so (counting it either way)."""
        verdict = self.commands.judge(command)
        if verdict is Verdict.DISARMED:
            self.counts.disarmed_commands += 1
            return False
        if verdict is Verdict.STALE:
            self.counts.stale_commands += 1
            return False
        if verdict is Verdict.REPEAT:
            self.counts.repeated_commands += 1
            return False
        self._duty = CommandFilter.duty(command)
        self.counts.commands_applied += 1
        if self.watchdog.feed(now):
            self._send_status()  # tell the host the watchdog is armed (again)
        return True

    def _trip(self) -> None:
        self._duty = (0, 0)
        log.info("device watchdog tripped: motors stopped")
        self._send_status()

    # -- lockstep ---------------------------------------------------------------------

    def _lockstep_tick(self, stop: threading.Event) -> None:
        """One exchange: send a sweep, wait for its answer, step the world (or count a miss)."""
        seq = self._send_sweep()
        deadline = time.monotonic() + self.config.reply_timeout_s
        while not stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            answered = False
            for command in self._handle(self.transport.poll(remaining)):
                # A STOP out of turn (the host's watchdog or exit) is obeyed but
                # is no answer: only the answer to the pending frame steps the world,
                # and the STOP that arms the device answers nothing (a host that
                # just connected names a frame it never saw). Commands read after
                # the answer in the same batch are obeyed too (the exit STOP often
                # arrives with the last answer).
                armed = self.commands.armed
                applied = self._obey(command, time.monotonic())
                if applied and armed and command.answers_seq == seq and not answered:
                    self._step_world()
                    answered = True
            if answered:
                return
        # No answer in time (or no host to ask, or it left): the watchdog counts it either way.
        if seq is not None and self.transport.connected and self.transport.host_present():
            self.counts.lost_exchanges += 1
        else:
            self.counts.exchanges_without_host += 1
        sent = self.counts.sensor_frames_sent
        if self.watchdog.miss(time.monotonic(), self._t0, sent, self.config.watchdog_frames):
            self._trip()

    # -- realtime -----------------------------------------------------------------------

    def _realtime_loop(self, stop: threading.Event) -> None:
        """One control period: sweep out, then obey commands until the next sweep is due."""
        cfg = self.config
        now = time.monotonic()
        if self._next_sweep_s is None:  # first call: sweep now, the world starts
            self._next_sweep_s = now
            self._next_status_s = now + cfg.status_period_s
        elif now >= self._next_sweep_s:
            self._step_world()  # the period since the last sweep, at the current duty
        if now >= self._next_sweep_s:
            if self.finished.is_set():
                return
            self._send_sweep()
            self._next_sweep_s += CONTROL_PERIOD_S
            if self._next_sweep_s < now:  # fell behind (stall, slow host): skip, count
                self.counts.sweep_overruns += 1
                self._next_sweep_s = now + CONTROL_PERIOD_S
        if now >= self._next_status_s:
            self._send_status()
            self._next_status_s += cfg.status_period_s
        if self.watchdog.check(
            now, self._t0, self.counts.sensor_frames_sent, cfg.watchdog_timeout_s
        ):
            self._trip()
        wait = self._next_sweep_s - time.monotonic()
        if self.watchdog.state is WatchdogState.ARMED and self.watchdog.last_command_s is not None:
            wait = min(
                wait, self.watchdog.last_command_s + cfg.watchdog_timeout_s - time.monotonic()
            )
        for command in self._handle(self.transport.poll(max(0.0, min(wait, 0.05)))):
            self._obey(command, time.monotonic())

    # -- timed faults ---------------------------------------------------------------------

    def _timed_faults(self, stop: threading.Event) -> None:
        spec = self.injector.spec
        elapsed, sent = self._elapsed(), self.counts.sensor_frames_sent
        if spec.stall and not self._stall_done and spec.stall.at.reached(elapsed, sent):
            self._stall_done = True
            self.injector.record_event("stall", elapsed, spec.stall.duration_s, sent)
            log.info("fault: device stalls for %.3f s", spec.stall.duration_s)
            stop.wait(spec.stall.duration_s)  # frozen: no reads, no writes, world paused
            self.counts.rx_discarded_after_stall += self.transport.discard_input()
            self._flags |= FaultFlags.RX_OVERFLOW
            if self._next_sweep_s is not None:
                self._next_sweep_s = time.monotonic()
        d = spec.disconnect
        if d and not self._disconnect_done and d.at.reached(elapsed, sent):
            self._disconnect_done = True
            self._down_until = time.monotonic() + d.duration_s
            self.injector.record_event("disconnect", elapsed, d.duration_s, sent)
            log.info("fault: port %s disappears for %.3f s", self.path, d.duration_s)
            self.transport.disconnect()
        if self._down_until is not None and time.monotonic() >= self._down_until:
            self._down_until = None
            self.transport.reconnect()
            log.info("fault: port %s is back", self.path)

    # -- report ---------------------------------------------------------------------------

    def summary(self) -> dict:
        """Everything the run did, JSON-ready (the ``--summary`` file)."""
        return summary_of(self, self.world.episodes, self._elapsed())
