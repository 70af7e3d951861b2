"""The host's side of the wire: links to the microcontroller, opened by URL.

``open_link("serial:/dev/ttyUSB0")`` or ``open_link("can:slcan:/dev/ttyACM0")``
gives a :class:`Link`; serial and CAN links fill one :class:`LinkCounters`
under the same names. Nothing here imports the emulated device.
"""

from echodrive.firmware_bridge.host.base import (
    DEFAULT_SEND_TIMEOUT_S,
    DeviceReset,
    Link,
    LinkCounters,
    open_error,
    open_link,
)
from echodrive.firmware_bridge.host.url import LinkUrl, link_url_for, parse_link_url
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, DEFAULT_BITRATE, LinkKind

__all__ = [
    "DEFAULT_BAUD",
    "DEFAULT_BITRATE",
    "DEFAULT_SEND_TIMEOUT_S",
    "DeviceReset",
    "Link",
    "LinkCounters",
    "LinkKind",
    "LinkUrl",
    "link_url_for",
    "open_error",
    "open_link",
    "parse_link_url",
]
