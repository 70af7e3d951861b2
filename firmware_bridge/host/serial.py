"""The serial link: COBS frames (``codec/serial_codec.py``) over a UART with pyserial."""

from __future__ import annotations

import collections
import os
import select
import time

import serial

from echodrive.errors import LinkError
from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.host.base import Link, open_error
from echodrive.firmware_bridge.host.url import LinkUrl
from echodrive.firmware_bridge.messages import Message

READ_CHUNK_BYTES = 4096  # upper bound per read; a sensor frame is a few dozen bytes


class SerialLink(Link):
    """A UART to the microcontroller, e.g. ``serial:/dev/ttyUSB0?baud=250000``.

    The port is opened exclusively (a second host gets "busy" instead of
    stealing bytes). Any pyserial URL works as the path, e.g. ``loop://``.
    """

    _io_errors = (OSError, serial.SerialException)

    def __init__(self, url: LinkUrl) -> None:
        super().__init__(url)
        try:
            self._port = serial.serial_for_url(
                url.channel, baudrate=url.baud, timeout=0, write_timeout=0, exclusive=True
            )
        except (OSError, serial.SerialException, ValueError) as exc:
            raise open_error(url, exc) from exc
        self._decoder = FrameDecoder()
        self._queue: collections.deque[Message] = collections.deque()
        # Real ports wait in select() and leave pyserial's timeouts alone: every
        # assignment to port.timeout re-runs tcsetattr (about 8 us, 2-3 per cycle).
        try:
            self._fd: int | None = self._port.fileno()
        except (AttributeError, OSError, serial.SerialException):
            self._fd = None  # URL handlers such as loop:// have no descriptor
        if url.settle_s > 0:
            time.sleep(url.settle_s)  # boards that reset on open print boot noise first
            try:
                self._port.reset_input_buffer()
            except (OSError, serial.SerialException) as exc:
                self._port.close()
                raise open_error(url, exc) from exc

    def _send_internal(self, message: Message, timeout: float) -> None:
        frame = encode(message)
        if self._fd is not None:
            # A frame fits the tty buffer: one write() is all it takes. pyserial's
            # write() adds a select() per call (~13 us of a ~45 us send, measured).
            written = os.write(self._fd, frame)
            if written == len(frame):
                return
            frame = frame[written:]  # buffer full: let pyserial wait, honouring the timeout
        if self._port.write_timeout != timeout:
            self._port.write_timeout = timeout
        try:
            self._port.write(frame)
        except serial.SerialTimeoutException as exc:
            raise LinkError(
                f"{self.url.text}: write timed out after {timeout:g} s, the device is not "
                "reading; check it is powered and running, then reconnect with open_link"
            ) from exc

    def _recv_internal(self, timeout: float) -> Message | None:
        deadline = time.monotonic() + timeout
        while True:
            if self._queue:
                return self._queue.popleft()
            remaining = max(0.0, deadline - time.monotonic())
            data = self._read_some(remaining)
            if data:
                self._queue.extend(self._decoder.feed(data))
            if remaining <= 0.0 and not self._queue:
                return None  # one read past the deadline: endless garbage cannot hold us

    def _read_some(self, timeout: float) -> bytes:
        """Whatever bytes arrive within ``timeout`` [s] (possibly none)."""
        if self._fd is None:
            self._port.timeout = timeout
            waiting = self._port.in_waiting
            return self._port.read(min(max(1, waiting), READ_CHUNK_BYTES))
        ready, _, _ = select.select([self._fd], [], [], timeout)
        if not ready:
            return b""
        return self._port.read(READ_CHUNK_BYTES)  # timeout 0: what is there; EIO if gone

    def _close_internal(self) -> None:
        self._port.close()

    def _decoder_counters(self) -> DecoderCounters:
        return self._decoder.stats.counters()
