"""The physical links both ends share: their kinds, default rates and wire times.

The host's link URLs, the emulated device, its announcement line and the HIL
runner all name a link by one :class:`LinkKind`; every default rate is defined
here once. Stdlib only: this module is on the car's path.
"""

from __future__ import annotations

import enum

__all__ = [
    "CAN_FRAME_OVERHEAD_BITS",
    "DEFAULT_BAUD",
    "DEFAULT_BITRATE",
    "SLCAN_TTY_BAUD",
    "UART_BITS_PER_BYTE",
    "LinkKind",
    "can_frame_bits",
    "wire_time_s",
]

#: [bit/s] UART rate of serial links, the firmware's default: exact at 16 MHz
#: (docs/firmware.md, "Baud rate"); 115,200 stays selectable (``?baud=115200``).
DEFAULT_BAUD = 250_000
SLCAN_TTY_BAUD = 115_200  # [bit/s] tty rate of slcan adapters (USB CDC ones ignore it)
DEFAULT_BITRATE = 500_000  # [bit/s] nominal CAN bit rate of the car's bus
UART_BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
#: Nominal bits of a CAN 2.0A data frame besides its data (SOF, ID, control,
#: CRC, ACK, EOF, intermission), bit stuffing not counted.
CAN_FRAME_OVERHEAD_BITS = 47  # [bit]


class LinkKind(str, enum.Enum):
    """What carries the messages; the value is the emulator's announcement word."""

    SERIAL = "serial"  # COBS frames on a UART (or a pty)
    CAN_SLCAN = "can-slcan"  # CAN frames through a Lawicel slcan USB adapter (or its emulation)
    CAN_SOCKETCAN = "can-socketcan"  # Linux SocketCAN, e.g. a Pi with an MCP2515 HAT
    CAN_VIRTUAL = "can-virtual"  # python-can's in-process virtual bus (tests)

    @property
    def is_can(self) -> bool:
        return self is not LinkKind.SERIAL

    @property
    def can_interface(self) -> str | None:
        """The python-can interface name (``slcan``, ``socketcan``, ``virtual``); None for serial."""
        return self.value.removeprefix("can-") if self.is_can else None

    @classmethod
    def of_can_interface(cls, interface: str) -> LinkKind:
        """The CAN kind whose python-can interface is ``interface``; ValueError if none."""
        return cls(f"can-{interface}")


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Time to send ``n_bytes`` over an 8N1 UART at ``baud`` [s]."""
    return n_bytes * UART_BITS_PER_BYTE / baud


def can_frame_bits(data_bytes: int) -> int:
    """Nominal size of one CAN 2.0A data frame carrying ``data_bytes`` [bit]."""
    return CAN_FRAME_OVERHEAD_BITS + 8 * data_bytes
