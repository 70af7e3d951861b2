"""Settings of the emulated microcontroller, each default defined once and checked once.

``echodrive emulate``, ``echodrive hil`` and the tests build an
:class:`EmulatorConfig`; they take their defaults from here instead of
restating them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.device.fault_spec import FaultSpec
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, LinkKind
from echodrive.sim.scenario import DEFAULT_SCENARIO, ScenarioConfig

__all__ = [
    "CLI_LINK_KINDS",
    "DEFAULT_MAX_STEPS",
    "DEFAULT_SCENARIO",
    "DEVICES",
    "FIRMWARE_VERSION",
    "MAX_HELD_SWEEPS",
    "REPLY_TIMEOUT_S",
    "STATUS_EVERY_FRAMES",
    "STATUS_PERIOD_S",
    "WATCHDOG_FRAMES",
    "WATCHDOG_TIMEOUT_S",
    "Device",
    "EmulatorConfig",
    "Mode",
]

FIRMWARE_VERSION = 0x0200  # major << 8 | minor of the emulated firmware
#: [sweeps] A missed ping repeats the sensor's last good reading (HELD) at most
#: this many sweeps in a row: ED_MAX_HELD_SWEEPS of firmware/src/board_config.h.
MAX_HELD_SWEEPS = 2
WATCHDOG_TIMEOUT_S = 0.25  # [s] realtime: motors stop this long after the last valid command
REPLY_TIMEOUT_S = 0.05  # [s] lockstep: wait this long for the answer to a frame
WATCHDOG_FRAMES = 5  # lockstep: missed exchanges in a row that stop the motors
STATUS_EVERY_FRAMES = 50  # lockstep: a DEVICE_STATUS after this many sensor frames
STATUS_PERIOD_S = 1.0  # [s] realtime: DEVICE_STATUS period
DEFAULT_MAX_STEPS = ScenarioConfig().max_steps  # steps per episode, as the simulator
MIN_BAUD, MAX_BAUD = 300, 4_000_000  # [bit/s] UART rates the emulator accepts
MAX_TIMEOUT_S = 60.0  # [s] longest watchdog or reply timeout accepted

#: The ``--link-kind`` choices of ``echodrive emulate`` and ``echodrive hil``:
#: the wires a separate process can open on a pty.
CLI_LINK_KINDS: dict[str, LinkKind] = {"serial": LinkKind.SERIAL, "can": LinkKind.CAN_SLCAN}


class Device(enum.Enum):
    """What plays the microcontroller: the Python emulator, or the real firmware on simavr."""

    EMULATOR = "emulator"
    FIRMWARE = "firmware"


#: The ``--device`` choices of ``echodrive emulate`` and ``echodrive hil``.
DEVICES = tuple(d.value for d in Device)


class Mode(enum.Enum):
    """How the device paces the world (see the emulator's module docstring)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass(frozen=True)
class EmulatorConfig:
    """Settings of one emulator run (the CLI flags of ``echodrive emulate``)."""

    link_kind: LinkKind = LinkKind.SERIAL
    device: Device = Device.EMULATOR
    port: str | None = None  # pty link path to create, existing port, or virtual channel name
    mode: Mode = Mode.LOCKSTEP
    seed: int = 0  # episode i uses seed + i
    faults: FaultSpec = field(default_factory=FaultSpec)
    scenario: str = DEFAULT_SCENARIO
    episodes: int | None = None  # stop after this many episodes; None: run until stopped
    steps: int | None = None  # lockstep: world steps in all, then wait for the host to leave
    max_steps: int = DEFAULT_MAX_STEPS  # per episode
    baud: int = DEFAULT_BAUD  # [bit/s] serial rate (pacing in realtime)
    watchdog_frames: int = WATCHDOG_FRAMES
    watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S  # [s]
    reply_timeout_s: float = REPLY_TIMEOUT_S  # [s]
    status_every_frames: int = STATUS_EVERY_FRAMES
    status_period_s: float = STATUS_PERIOD_S  # [s]
    render: bool = False

    def __post_init__(self) -> None:
        checks = (
            ("episodes", self.episodes is None or self.episodes >= 1, ">= 1"),
            ("steps", self.steps is None or self.steps >= 1, ">= 1"),
            ("max_steps", self.max_steps >= 1, ">= 1"),
            ("baud", MIN_BAUD <= self.baud <= MAX_BAUD, f"in {MIN_BAUD}..{MAX_BAUD}"),
            ("watchdog_frames", self.watchdog_frames >= 1, ">= 1"),
            (
                "watchdog_timeout_s",
                0 < self.watchdog_timeout_s <= MAX_TIMEOUT_S,
                f"in (0, {MAX_TIMEOUT_S:g}]",
            ),
            (
                "reply_timeout_s",
                0 < self.reply_timeout_s <= MAX_TIMEOUT_S,
                f"in (0, {MAX_TIMEOUT_S:g}]",
            ),
            ("status_every_frames", self.status_every_frames >= 1, ">= 1"),
            ("status_period_s", self.status_period_s > 0, "> 0"),
            ("seed", self.seed >= 0, ">= 0"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise ConfigError(f"emulator: {name}={getattr(self, name)!r} must be {allowed}")
        if self.device is Device.FIRMWARE:
            self._check_firmware()
        if self.steps is not None and self.mode is not Mode.LOCKSTEP:
            raise ConfigError("emulator: a step budget (steps) needs lockstep mode")
        if self.link_kind is LinkKind.CAN_SOCKETCAN:
            raise ConfigError(
                "emulator: it speaks serial, can-slcan or can-virtual, not can-socketcan"
            )
        if self.link_kind is LinkKind.CAN_VIRTUAL and not self.port:
            raise ConfigError("emulator: a can-virtual link needs port=CHANNEL_NAME")
        if self.faults.disconnect is not None and self.link_kind is LinkKind.CAN_VIRTUAL:
            raise ConfigError("fault spec: disconnect_at needs a pty link, not can-virtual")
        if self.faults.rx_bytes_faulty and self.link_kind is not LinkKind.SERIAL:
            raise ConfigError("fault spec: rxdrop/rxflip act on serial bytes; not for CAN links")

    def _check_firmware(self) -> None:
        """What the firmware on simavr cannot do: it speaks serial, with no injected faults."""
        if self.link_kind is not LinkKind.SERIAL:
            raise ConfigError(
                f"device firmware: it speaks serial (a UART), not {self.link_kind.value}"
            )
        if self.faults.to_string():
            raise ConfigError("device firmware: fault injection is an emulator feature (--faults)")
        if self.render:
            raise ConfigError("device firmware: --render is an emulator feature")
