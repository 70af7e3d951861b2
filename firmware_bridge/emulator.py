"""The device emulator: the car's microcontroller, its motors and sensors, in the simulated world.

It speaks the wire protocol exactly as firmware would (see docs/emulator.md):
it sends SENSOR_RANGES sweeps and DEVICE_STATUS, obeys MOTOR_COMMAND, and
stops the motors by itself when commands stop coming (device watchdog).

- ``lockstep``: one sensor frame per command. After sending frame k the
  device waits up to ``reply_timeout_s`` for the MOTOR_COMMAND answering k;
  only then does the world step. A miss re-sends a fresh frame of the same
  world state with the next seq; ``watchdog_frames`` misses in a row stop
  the motors. Deterministic for a seed, as fast as the link allows.
- ``realtime``: the world steps every ``CONTROL_PERIOD_S`` on the wall clock,
  one HC-SR04 sweep per period (:data:`FIRING_GROUPS`), wire time paced at
  the baud rate, and the watchdog stops the motors 250 ms after the last
  valid command.

Episode ``i`` resets the world with seed ``seed + i``, the rule of
``echodrive evaluate --seeds``, so without faults a lockstep run reproduces
pure simulation of the same policy on the same seeds.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.device_transport import (
    DeviceTransport,
    SerialTransport,
    SlcanTransport,
    VirtualCanTransport,
)
from echodrive.firmware_bridge.faults import FaultInjector, FaultSpec
from echodrive.firmware_bridge.messages import (
    MIN_RANGE_MM,
    NO_ECHO_MM,
    DeviceStatus,
    FaultFlags,
    Heartbeat,
    MotorCommand,
    SensorFrame,
    SensorStatus,
    WatchdogState,
)
from echodrive.layout import DEFAULT_DUTY_PERMILLE, NO_ECHO_M, NUM_SENSORS, RANGE_MIN_M, Action
from echodrive.sim import CONTROL_PERIOD_S, UrbanEnv

log = logging.getLogger(__name__)

FIRMWARE_VERSION = 0x0100  # major << 8 | minor of the emulated firmware
WATCHDOG_TIMEOUT_S = 0.25  # [s] realtime: motors stop this long after the last valid command
REPLY_TIMEOUT_S = 0.05  # [s] lockstep: wait this long for the answer to a frame
WATCHDOG_FRAMES = 5  # lockstep: missed exchanges in a row that stop the motors
STATUS_EVERY_FRAMES = 50  # lockstep: a DEVICE_STATUS after this many sensor frames
STATUS_PERIOD_S = 1.0  # [s] realtime: DEVICE_STATUS period
#: HC-SR04 firing schedule (realtime): three slots per sweep; each slot fires
#: sensors at least 75 degrees apart together, and angular neighbours are
#: always in different slots, so their pings are at least one slot
#: (33.3 ms >= 29 ms) apart, also across sweeps. One sweep per control period.
FIRING_GROUPS: tuple[tuple[int, ...], ...] = ((0, 3, 6), (1, 4), (2, 5))
SLOT_S = CONTROL_PERIOD_S / len(FIRING_GROUPS)  # [s] 33.3 ms between firing slots
MIN_CROSSTALK_GAP_S = 0.029  # [s] HC-SR04: neighbours' pings at least this far apart
_U16, _U32 = 0xFFFF, 0xFFFF_FFFF
_MIN_READING_M = float(np.float32(RANGE_MIN_M))  # [m] the sim's float32 2 cm


class LinkKind(enum.Enum):
    """Which wire the emulated device speaks on."""

    SERIAL = "serial"  # COBS frames on a pty (or a given serial port)
    CAN_SLCAN = "can-slcan"  # CAN frames through an emulated slcan adapter on a pty
    CAN_VIRTUAL = "can-virtual"  # CAN frames on python-can's in-process virtual bus


class Mode(enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass(frozen=True)
class EmulatorConfig:
    """Settings of one emulator run (the CLI flags of ``echodrive emulate``)."""

    link_kind: LinkKind = LinkKind.SERIAL
    port: str | None = None  # pty link path to create, existing port, or virtual channel name
    mode: Mode = Mode.LOCKSTEP
    seed: int = 0  # episode i uses seed + i
    faults: FaultSpec = field(default_factory=FaultSpec)
    scenario: str = "urban"
    episodes: int | None = None  # stop after this many episodes; None: run until stopped
    max_steps: int = 1000  # per episode, as the simulator
    baud: int = 115200  # [bit/s] serial rate (pacing in realtime)
    watchdog_frames: int = WATCHDOG_FRAMES
    watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S  # [s]
    reply_timeout_s: float = REPLY_TIMEOUT_S  # [s]
    status_every_frames: int = STATUS_EVERY_FRAMES
    status_period_s: float = STATUS_PERIOD_S  # [s]
    render: bool = False

    def __post_init__(self) -> None:
        checks = (
            ("episodes", self.episodes is None or self.episodes >= 1, ">= 1"),
            ("max_steps", self.max_steps >= 1, ">= 1"),
            ("baud", 300 <= self.baud <= 4_000_000, "in 300..4000000"),
            ("watchdog_frames", self.watchdog_frames >= 1, ">= 1"),
            ("watchdog_timeout_s", 0 < self.watchdog_timeout_s <= 60, "in (0, 60]"),
            ("reply_timeout_s", 0 < self.reply_timeout_s <= 60, "in (0, 60]"),
            ("status_every_frames", self.status_every_frames >= 1, ">= 1"),
            ("status_period_s", self.status_period_s > 0, "> 0"),
            ("seed", self.seed >= 0, ">= 0"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise ConfigError(f"emulator: {name}={getattr(self, name)!r} must be {allowed}")
        if self.link_kind is LinkKind.CAN_VIRTUAL and not self.port:
            raise ConfigError("emulator: a can-virtual link needs port=CHANNEL_NAME")


@dataclass(frozen=True)
class DriveModel:
    """Differential drive: wheel speed proportional to duty, no slip, no motor lag.

    ``v = (l + r) / sum_ref * v_ref`` and ``omega = (r - l) / diff_ref * omega_ref``,
    with the references taken from the FORWARD and LEFT rows of
    :data:`~echodrive.layout.DEFAULT_DUTY_PERMILLE` and the simulator's twist
    table, so those duties give the table's (speed, turn rate) bit for bit
    (the ratios are exactly +-1 or 0) and other duties a continuous twist.
    Physically: full duty drives a wheel at ``2 * v_ref * 1000 / sum_ref``
    m/s and the wheel track is ``v_wheel_max * diff_ref / 1000 / omega_ref``.
    """

    sum_ref_permille: int
    v_ref_mps: float  # [m/s]
    diff_ref_permille: int
    omega_ref_radps: float  # [rad/s]

    @classmethod
    def calibrated(cls, twist: np.ndarray) -> DriveModel:
        """Fit to the simulator's ``(4, 2)`` twist table; ConfigError if the table is not a
        differential drive the default duties can reproduce exactly."""
        fl, fr = DEFAULT_DUTY_PERMILLE[Action.FORWARD]
        ll, lr = DEFAULT_DUTY_PERMILLE[Action.LEFT]
        model = cls(fl + fr, float(twist[Action.FORWARD, 0]), lr - ll, float(twist[Action.LEFT, 1]))
        for action in Action:
            got = model.twist(*DEFAULT_DUTY_PERMILLE[action])
            want = (float(twist[action, 0]), float(twist[action, 1]))
            if got != want:
                raise ConfigError(
                    f"drive model: duty {DEFAULT_DUTY_PERMILLE[action]} gives {got} for "
                    f"{action.name}, the simulator wants {want}"
                )
        return model

    def twist(self, left_permille: int, right_permille: int) -> tuple[float, float]:
        """(speed [m/s], turn rate [rad/s], counter-clockwise positive) for two wheel duties."""
        v = (left_permille + right_permille) / self.sum_ref_permille * self.v_ref_mps
        omega = (right_permille - left_permille) / self.diff_ref_permille * self.omega_ref_radps
        return v, omega

    @property
    def wheel_speed_max_mps(self) -> float:
        return 2.0 * self.v_ref_mps * 1000.0 / self.sum_ref_permille

    @property
    def track_m(self) -> float:
        return self.wheel_speed_max_mps * self.diff_ref_permille / 1000.0 / self.omega_ref_radps


def sweep_from_obs(obs: np.ndarray) -> tuple[list[int], list[int], int]:
    """Simulator readings [m] -> (ranges [mm], status, readings clamped) as firmware reports them.

    The sim quantises to whole centimetres, so ``mm = 10 * cm`` exactly and
    the host's ``float32(mm / 1000)`` gives back the very same float32.
    4.0 m means no echo: NO_ECHO_MM with the NO_ECHO bit. A reading the
    HC-SR04 cannot produce (inside the 2 cm blind zone, or NaN) is clamped as
    firmware would (blind zone -> 20 mm; NaN -> no echo with TIMEOUT) and
    counted, since it means the world model misbehaved.
    """
    ranges: list[int] = []
    status: list[int] = []
    clamped = 0
    for x in obs.tolist():
        if x >= NO_ECHO_M:
            ranges.append(NO_ECHO_MM)
            status.append(int(SensorStatus.NO_ECHO))
        elif x >= _MIN_READING_M:
            ranges.append(round(x * 100.0) * 10)
            status.append(int(SensorStatus.OK))
        elif x == x:  # below the blind zone
            clamped += 1
            ranges.append(MIN_RANGE_MM)
            status.append(int(SensorStatus.OK))
        else:  # NaN
            clamped += 1
            ranges.append(NO_ECHO_MM)
            status.append(int(SensorStatus.NO_ECHO | SensorStatus.TIMEOUT))
    return ranges, status, clamped


def outcome_of(collision: str | None) -> str:
    """The paper's per-episode class (Section IV-B): no crash TP, obstacle FP, border FN."""
    return {None: "tp", "obstacle": "fp", "border": "fn"}[collision]


class MotorWatchdog:
    """Stops the motors when valid commands stop; trips only after a command was seen.

    At boot the motors are already stopped, so the watchdog does not trip
    before the host's first command (nor twice without a command between).
    """

    def __init__(self) -> None:
        self.state = WatchdogState.ARMED
        self.last_command_s: float | None = None  # [monotonic s]
        self.misses = 0
        self.trips: list[dict] = []

    def feed(self, now: float) -> bool:
        """A valid command arrived; True if this re-arms a tripped watchdog."""
        rearmed = self.state is WatchdogState.TRIPPED
        self.state = WatchdogState.ARMED
        self.last_command_s = now
        self.misses = 0
        return rearmed

    def _trip(self, now: float, t0: float, frame: int) -> bool:
        if self.state is WatchdogState.TRIPPED or self.last_command_s is None:
            return False
        self.state = WatchdogState.TRIPPED
        latency = now - self.last_command_s
        self.trips.append(
            {"at_s": round(now - t0, 6), "frame": frame, "latency_s": round(latency, 6)}
        )
        return True

    def miss(self, now: float, t0: float, frame: int, limit: int) -> bool:
        """Lockstep: one exchange went unanswered; True when this trips the watchdog."""
        self.misses += 1
        return self.misses >= limit and self._trip(now, t0, frame)

    def check(self, now: float, t0: float, frame: int, timeout_s: float) -> bool:
        """Realtime: True when the last valid command is older than ``timeout_s``."""
        if self.last_command_s is None or now - self.last_command_s < timeout_s:
            return False
        return self._trip(now, t0, frame)


def make_transport(config: EmulatorConfig, injector: FaultInjector) -> DeviceTransport:
    """The device side of the wire ``config`` asks for."""
    pace = config.mode is Mode.REALTIME
    if config.link_kind is LinkKind.SERIAL:
        return SerialTransport(injector, config.port, config.baud, pace)
    if config.link_kind is LinkKind.CAN_SLCAN:
        return SlcanTransport(injector, config.port, pace)
    return VirtualCanTransport(injector, str(config.port), pace)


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
        if config.faults.disconnect is not None and config.link_kind is LinkKind.CAN_VIRTUAL:
            raise ConfigError("fault spec: disconnect_at needs a pty link, not can-virtual")
        if config.faults.rx_bytes_faulty and config.link_kind is not LinkKind.SERIAL:
            raise ConfigError("fault spec: rxdrop/rxflip act on serial bytes; not for CAN links")
        self.env = UrbanEnv(
            config.scenario,
            max_steps=config.max_steps,
            render_mode="human" if config.render else None,
        )
        self.drive = DriveModel.calibrated(self.env.twist)
        self.transport = transport or make_transport(config, self.injector)
        self.watchdog = MotorWatchdog()
        self.episodes: list[dict] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.finished = threading.Event()  # set when the episode budget is spent
        self._duty = (0, 0)  # (left, right) [permille] the motors run at
        self._seq = {"sensor": 0, "status": 0}
        self._counts = dict.fromkeys(
            ("sensor_frames_sent", "status_frames_sent", "commands_received", "commands_applied",
             "stale_commands", "heartbeats_received", "unexpected_messages", "lost_exchanges",
             "exchanges_without_host",
             "world_steps", "rx_discarded_after_stall", "sweep_overruns", "readings_clamped"),
            0,
        )  # fmt: skip
        self._flags = FaultFlags.NONE
        self._t0 = time.monotonic()
        self._down_until: float | None = None  # [monotonic s] port returns then
        self._stall_done = self._disconnect_done = False
        self._obs = np.zeros(NUM_SENSORS, dtype=np.float32)
        self._episode_seed = config.seed
        self._next_sweep_s: float | None = None  # [monotonic s] realtime schedule
        self._next_status_s = 0.0  # [monotonic s]
        self._greeted = 0  # host arrivals already greeted with a DEVICE_STATUS
        self._closed = False
        self._begin_episode()

    # -- identity ----------------------------------------------------------------

    @property
    def path(self) -> str | None:
        """The stable path the host opens (``/tmp/echodrive-emu-*/ttyEMU0``), or the channel."""
        return self.transport.path

    @property
    def announcement(self) -> str:
        """The first stdout line of ``echodrive emulate``: ``serial PATH`` / ``can-slcan PATH``."""
        return f"{self.transport.kind} {self.transport.path}"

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
        self.env.close()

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
        while not (stop.is_set() or self._stop.is_set() or self.finished.is_set()):
            self._timed_faults(stop)
            self._greet_new_host()
            loop(stop)
        self.transport.flush(timeout_s=0.5)
        return self.summary()

    # -- world --------------------------------------------------------------------------

    def _begin_episode(self) -> None:
        self._episode_seed = self.config.seed + len(self.episodes)
        self._obs, _ = self.env.reset(seed=self._episode_seed)

    def _step_world(self) -> None:
        v, omega = self.drive.twist(*self._duty)
        obs, _, terminated, truncated, info = self.env.step_twist(v, omega)
        self._obs = obs
        self._counts["world_steps"] += 1
        if terminated or truncated:
            with self._lock:
                self.episodes.append(
                    {
                        "seed": self._episode_seed,
                        "outcome": outcome_of(info["collision"] if terminated else None),
                        "steps": info["step"],
                        "distance_m": info["distance_m"],
                    }
                )
            if self.config.episodes is not None and len(self.episodes) >= self.config.episodes:
                self.finished.set()
                return
            self._begin_episode()

    # -- the wire ------------------------------------------------------------------------

    def _elapsed(self) -> float:
        return time.monotonic() - self._t0

    def _device_time_us(self) -> int:
        if self.config.mode is Mode.LOCKSTEP:  # simulated time: deterministic
            seconds = self._counts["world_steps"] * CONTROL_PERIOD_S
        else:
            seconds = self._elapsed()
        return round(seconds * 1e6) & _U32

    def _send_sweep(self) -> int | None:
        """Send the current world state as one SENSOR_RANGES frame; its seq, or None if no
        host could receive it."""
        if not (self.transport.connected and self.transport.host_present()):
            # Nobody to hear it: no fault draws either, so what the host sees
            # is exactly what the counters say.
            self.transport.messages_dropped_no_host += 1
            return None
        ranges, status, clamped = sweep_from_obs(self._obs)
        if clamped:
            if not self._counts["readings_clamped"]:
                log.warning("world reading outside the HC-SR04 model: %s (clamped)", self._obs)
            self._counts["readings_clamped"] += clamped
        if self.injector.spec.sensors_faulty:
            sent = self._counts["sensor_frames_sent"]
            self.injector.corrupt_readings(ranges, status, self._elapsed(), sent)
        seq = self._seq["sensor"]
        frame = SensorFrame(tuple(ranges), tuple(status), self._device_time_us(), seq)
        if not self.transport.send(frame):
            return None
        self._seq["sensor"] = (seq + 1) & 0xFF
        self._counts["sensor_frames_sent"] += 1
        lockstep = self.config.mode is Mode.LOCKSTEP
        if lockstep and self._counts["sensor_frames_sent"] % self.config.status_every_frames == 0:
            self._send_status()
        return seq

    def _send_status(self) -> None:
        flags = self._flags
        if self.watchdog.state is WatchdogState.TRIPPED:
            flags |= FaultFlags.WATCHDOG_TRIPPED
        t = self.transport
        status = DeviceStatus(
            firmware_version=FIRMWARE_VERSION,
            fault_flags=int(flags),
            watchdog=int(self.watchdog.state),
            crc_errors=min(t.rx_crc_errors, _U16),
            framing_errors=min(t.rx_framing_errors, _U16),
            commands_received=self._counts["commands_received"] & _U32,
            seq=self._seq["status"],
        )
        if t.send(status):
            self._seq["status"] = (self._seq["status"] + 1) & 0xFF
            self._counts["status_frames_sent"] += 1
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
                self._counts["commands_received"] += 1
                commands.append(m)
            elif type(m) is Heartbeat:
                self._counts["heartbeats_received"] += 1
            else:
                self._counts["unexpected_messages"] += 1
        return commands

    def _apply(self, command: MotorCommand, now: float) -> None:
        self._duty = (command.left_permille, command.right_permille)
        self._counts["commands_applied"] += 1
        if self.watchdog.feed(now):
            self._send_status()  # tell the host the watchdog is armed again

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
            for command in self._handle(self.transport.poll(remaining)):
                if seq is not None and command.answers_seq == seq:
                    self._apply(command, time.monotonic())
                    self._step_world()
                    return
                self._counts["stale_commands"] += 1
        # No answer in time (or no host to ask): the watchdog counts it either way.
        self._counts["lost_exchanges" if seq is not None else "exchanges_without_host"] += 1
        sent = self._counts["sensor_frames_sent"]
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
                self._counts["sweep_overruns"] += 1
                self._next_sweep_s = now + CONTROL_PERIOD_S
        if now >= self._next_status_s:
            self._send_status()
            self._next_status_s += cfg.status_period_s
        if self.watchdog.check(
            now, self._t0, self._counts["sensor_frames_sent"], cfg.watchdog_timeout_s
        ):
            self._trip()
        wait = self._next_sweep_s - time.monotonic()
        if self.watchdog.state is WatchdogState.ARMED and self.watchdog.last_command_s is not None:
            wait = min(
                wait, self.watchdog.last_command_s + cfg.watchdog_timeout_s - time.monotonic()
            )
        for command in self._handle(self.transport.poll(max(0.0, min(wait, 0.05)))):
            self._apply(command, time.monotonic())

    # -- timed faults ---------------------------------------------------------------------

    def _timed_faults(self, stop: threading.Event) -> None:
        spec = self.injector.spec
        elapsed, sent = self._elapsed(), self._counts["sensor_frames_sent"]
        if spec.stall and not self._stall_done and spec.stall.at.reached(elapsed, sent):
            self._stall_done = True
            self.injector.record_event("stall", elapsed, spec.stall.duration_s, sent)
            log.info("fault: device stalls for %.3f s", spec.stall.duration_s)
            stop.wait(spec.stall.duration_s)  # frozen: no reads, no writes, world paused
            self._counts["rx_discarded_after_stall"] += self.transport.discard_input()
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
        with self._lock:
            episodes = [dict(e) for e in self.episodes]
        n = {k: sum(e["outcome"] == k for e in episodes) for k in ("tp", "fp", "fn")}
        denom = 2 * n["tp"] + n["fp"] + n["fn"]
        t = self.transport
        return {
            "announcement": self.announcement,
            "link_kind": self.config.link_kind.value,
            "mode": self.config.mode.value,
            "seed": self.config.seed,
            "scenario": self.config.scenario,
            "faults": self.config.faults.to_string(),
            "episodes": episodes,
            **n,
            "f1": (2 * n["tp"] / denom) if denom else None,
            "frames": {
                **self._counts,
                "messages_sent": t.messages_sent,
                "messages_received": t.messages_received,
                "messages_dropped_no_host": t.messages_dropped_no_host,
                "host_arrivals": t.host_arrivals,
                "units_dropped_full": t.units_dropped_full,
            },
            "bad_frames_received": t.rx_stats(),
            "faults_injected": self.injector.counters.as_dict(),
            "watchdog": {
                "trips": [dict(x) for x in self.watchdog.trips],
                "trip_count": len(self.watchdog.trips),
                "state": self.watchdog.state.name,
            },
            "drive_model": {
                "wheel_speed_max_mps": self.drive.wheel_speed_max_mps,
                "track_m": self.drive.track_m,
            },
            "elapsed_s": round(self._elapsed(), 6),
        }
