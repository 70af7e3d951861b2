"""Typed messages exchanged between the car computer and the microcontroller.

These dataclasses are the transport-neutral form of every message; the serial
codec (``codec/serial_codec.py``) and the CAN codec (``codec/can_codec.py``)
both encode and decode exactly these. Field units are in the names; the value
rules are in ``fields.py``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from echodrive.layout import NUM_SENSORS

#: The version byte of every serial frame; docs/protocol.md, "Protocol
#: versions", says what a peer of another version sees.
PROTOCOL_VERSION = 2
#: uint16 range value meaning "the ping got no echo within the timeout".
NO_ECHO_MM = 0xFFFF
MAX_RANGE_MM = 4000  # [mm] largest valid reading (HC-SR04 rated range)
MIN_RANGE_MM = 20  # [mm] smallest valid reading (blind zone)


class MsgType(enum.IntEnum):
    """Message type byte of the frame header."""

    SENSOR_RANGES = 0x01  # device -> host
    MOTOR_COMMAND = 0x02  # host -> device
    HEARTBEAT = 0x03  # both directions
    DEVICE_STATUS = 0x04  # device -> host


class SensorStatus(enum.IntFlag):
    """Per-sensor status bits (one byte per sensor)."""

    OK = 0x00
    NO_ECHO = 0x01  # ping timed out (~38 ms echo pulse): range is NO_ECHO_MM
    STUCK = 0x02  # firmware saw the same raw echo too many times in a row
    TIMEOUT = 0x04  # echo line never went low: sensor unplugged or broken
    STALE = 0x08  # reading older than one sweep
    HELD = 0x10  # this sweep's ping missed: the sensor's last good reading, repeated


class FaultFlags(enum.IntFlag):
    """Device fault bits reported in DEVICE_STATUS."""

    NONE = 0
    WATCHDOG_TRIPPED = 0x0001  # motors were stopped by the device watchdog
    SENSOR_FAULT = 0x0002
    BROWNOUT = 0x0004
    RX_OVERFLOW = 0x0008


class WatchdogState(enum.IntEnum):
    """State of the device-side motor watchdog."""

    ARMED = 0  # commands arriving in time; motors follow them
    TRIPPED = 1  # no valid command within the timeout; motors stopped
    DISABLED = 2
    DISARMED = 3  # since its last reset the device has had no STOP: it ignores motion


class ResetCause(enum.IntFlag):
    """Why the device last restarted (DEVICE_STATUS ``reset_cause``; the ATmega328P's MCUSR bits).

    No bit set means the cause is unknown (a bootloader cleared the register).
    """

    UNKNOWN = 0
    POWER_ON = 0x01
    EXTERNAL = 0x02  # the reset pin: a button, or a USB bridge's DTR when a port opens
    BROWN_OUT = 0x04  # the supply fell below the brown-out level
    WATCHDOG = 0x08  # the hardware watchdog: the main loop stalled


@dataclass(frozen=True)
class SensorFrame:
    """Seven ranges from one sweep, as the device measured them.

    ``ranges_mm`` holds ``NO_ECHO_MM`` where the ping got no echo.
    ``seq`` is the frame header's 8-bit sequence number; a MOTOR_COMMAND answers it.
    """

    ranges_mm: tuple[int, ...]
    status: tuple[int, ...]
    device_time_us: int  # uint32, wraps
    seq: int = 0

    def __post_init__(self) -> None:
        if len(self.ranges_mm) != NUM_SENSORS or len(self.status) != NUM_SENSORS:
            raise ValueError(
                f"SensorFrame needs {NUM_SENSORS} ranges and statuses, "
                f"got {len(self.ranges_mm)} and {len(self.status)}"
            )


@dataclass(frozen=True)
class MotorCommand:
    """What the motors should do, answering the sensor frame ``answers_seq``."""

    action: int  # echodrive.layout.Motion value (the policy's Action is one)
    left_permille: int  # int16, -1000..1000
    right_permille: int  # int16, -1000..1000
    answers_seq: int  # uint8
    seq: int = 0


@dataclass(frozen=True)
class Heartbeat:
    """Liveness ping, sent both ways when there is nothing else to say."""

    uptime_ms: int  # uint32
    seq: int = 0


@dataclass(frozen=True)
class DeviceStatus:
    """Device health: firmware version, faults, watchdog, reset cause and bad-frame counters."""

    firmware_version: int  # uint16, major << 8 | minor
    fault_flags: int  # FaultFlags, uint16
    watchdog: int  # WatchdogState, uint8
    crc_errors: int  # uint16, saturating
    framing_errors: int  # uint16, saturating
    commands_received: int  # uint32
    reset_cause: int = 0  # ResetCause bits of the last restart, uint8
    max_held_sweeps: int = 0  # [sweeps] longest run of HELD readings per sensor, 0..15
    unknown_motions: int = 0  # MOTOR_COMMANDs dropped for an unknown action code, uint8 saturating
    seq: int = 0


Message = SensorFrame | MotorCommand | Heartbeat | DeviceStatus
