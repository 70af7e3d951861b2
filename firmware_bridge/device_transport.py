"""The device side of the wire for the emulator: a pty serial port, slcan on a pty, a virtual CAN bus.

Each transport sends typed messages towards the host and polls for the host's
messages, applying the byte- or frame-level faults of a
:class:`~echodrive.firmware_bridge.faults.FaultInjector`. The base class owns
the transmit queue (injected latency, and UART or CAN wire time when pacing),
timeouts on ``time.monotonic`` and counters; backends implement only the
``_encode`` / ``_write`` / ``_wait_readable`` / ``_read`` steps.

A pty transport announces a *stable path*: a symlink (like udev's
``/dev/serial/by-id`` links) that points at the current ``/dev/pts/N``. A
simulated disconnect removes the link and closes the pty; the return makes a
new pty and points the same link at it, so the host reopens the same path.
"""

from __future__ import annotations

import abc
import contextlib
import errno
import os
import select
import stat
import tempfile
import time
import tty
from collections import deque
from pathlib import Path
from typing import Any

from echodrive.errors import ConfigError, LinkError
from echodrive.firmware_bridge.faults import FaultInjector
from echodrive.firmware_bridge.messages import Message
from echodrive.firmware_bridge.protocol import UART_BITS_PER_BYTE, FrameDecoder, encode

#: Nominal bits of a CAN 2.0A data frame besides its data (SOF, ID, control,
#: CRC, ACK, EOF, intermission), bit stuffing not counted.
CAN_FRAME_OVERHEAD_BITS = 47  # [bit]
_READ_CHUNK = 4096  # [bytes]
#: The device starts talking this long after a host opens the pty: pyserial
#: flushes the input buffer just after opening, which would eat a frame
#: written in between.
HOST_SETTLE_S = 0.05  # [s]


class DeviceTransport(abc.ABC):
    """Template for one device-side wire (see the module docstring).

    Args:
        injector: Applies and counts faults on what this wire carries.
        pace_bits_per_s: When set, each unit (serial frame or CAN frame) is
            held for its wire time at this rate before it is written, so the
            host receives it when real hardware would deliver its last bit.
    """

    #: First word of the emulator's announcement line ("serial PATH").
    kind: str = ""

    def __init__(self, injector: FaultInjector, pace_bits_per_s: float | None = None) -> None:
        self.injector = injector
        self.pace_bits_per_s = pace_bits_per_s
        self._tx: deque[tuple[float, Any]] = deque()  # (write at [monotonic s], unit)
        self._tx_free_at = 0.0  # [monotonic s] the wire is busy until then
        self.messages_sent = 0
        self.messages_received = 0
        self.messages_dropped_no_host = 0  # not sent: no host had the port open
        self.host_arrivals = 0  # times a host opened the port
        self.units_dropped_full = 0  # writes lost because the host was not reading
        self.connected = True
        self._closed = False
        self._rx_bits = 0  # [bit] wire size of the bytes or frames just read

    # -- the template ----------------------------------------------------------

    @property
    def path(self) -> str | None:
        """The stable path the host opens, or None for an in-process bus."""
        return None

    def send(self, message: Message) -> bool:
        """Queue ``message`` for the host with faults, latency and pacing; write what is due.

        Returns False, and sends nothing, while no host has the port open (or
        it is unplugged): such a frame could never arrive, so it is neither
        counted as sent nor given to the fault injector.
        """
        if not (self.connected and self.host_present()):
            self.messages_dropped_no_host += 1
            return False
        delay_s = self.injector.tx_delay_s()
        now = time.monotonic()
        for unit, bits in self._encode(message):
            start = max(now + delay_s, self._tx_free_at)
            wire_s = bits / self.pace_bits_per_s if self.pace_bits_per_s else 0.0
            self._tx_free_at = start + wire_s
            self._tx.append((self._tx_free_at, unit))
        self.messages_sent += 1
        self._flush_due(time.monotonic())
        return True

    def host_present(self) -> bool:
        """Whether a host has the port open now (always True where that cannot be seen)."""
        return True

    def poll(self, timeout_s: float) -> list[Message]:
        """Messages from the host within ``timeout_s`` (returns as soon as any arrive)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            now = time.monotonic()
            self._flush_due(now)
            wait = deadline - now
            if self._tx:
                wait = min(wait, self._tx[0][0] - now)
            if self.connected and self._wait_readable(max(0.0, wait)):
                messages = self._read()
                if self.pace_bits_per_s and self._rx_bits:
                    # The host's bytes reach a real UART/CAN controller only
                    # after their wire time; act on them no earlier.
                    time.sleep(self._rx_bits / self.pace_bits_per_s)
                self._rx_bits = 0
                if messages:
                    self.messages_received += len(messages)
                    return messages
            elif not self.connected:
                time.sleep(max(0.0, min(wait, 0.01)))
            if time.monotonic() >= deadline:
                self._flush_due(time.monotonic())
                return []

    def flush(self, timeout_s: float) -> None:
        """Write every queued unit, waiting at most ``timeout_s`` for their release times."""
        deadline = time.monotonic() + timeout_s
        while self._tx and time.monotonic() < deadline:
            time.sleep(max(0.0, min(self._tx[0][0], deadline) - time.monotonic()))
            self._flush_due(time.monotonic())

    def next_release_s(self) -> float | None:
        """When the next queued unit is due [monotonic s], or None if nothing is queued."""
        return self._tx[0][0] if self._tx else None

    def discard_input(self) -> int:
        """Drop whatever the host sent meanwhile (RX overflow after a stall); bytes or frames."""
        dropped = 0
        while self.connected and self._wait_readable(0.0):
            n = self._discard_pending()
            if n == 0:
                break
            dropped += n
        return dropped

    def _flush_due(self, now: float) -> None:
        while self._tx and self._tx[0][0] <= now:
            _, unit = self._tx.popleft()
            if self.connected:
                self._write(unit)

    def disconnect(self) -> None:
        """Make the port disappear (USB unplugged); only pty transports can."""
        raise ConfigError(f"{type(self).__name__} cannot simulate a disconnect")

    def reconnect(self) -> None:
        """Bring the port back after :meth:`disconnect`."""
        raise ConfigError(f"{type(self).__name__} cannot simulate a disconnect")

    def close(self) -> None:
        """Release the port; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.connected = False
        self._tx.clear()
        self._close()

    def __enter__(self) -> DeviceTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def rx_crc_errors(self) -> int:
        """Host->device frames the device's decoder rejected by CRC (for DEVICE_STATUS)."""
        return 0

    @property
    def rx_framing_errors(self) -> int:
        """Host->device frames rejected for framing, length or values (for DEVICE_STATUS)."""
        return 0

    def rx_stats(self) -> dict:
        """The device decoder's counters, JSON-ready."""
        return {}

    # -- backends --------------------------------------------------------------

    @abc.abstractmethod
    def _encode(self, message: Message) -> list[tuple[Any, int]]:
        """Encode with faults: a list of (unit to write, its wire size in bits)."""

    @abc.abstractmethod
    def _write(self, unit: Any) -> None: ...

    @abc.abstractmethod
    def _wait_readable(self, timeout_s: float) -> bool: ...

    @abc.abstractmethod
    def _read(self) -> list[Message]: ...

    @abc.abstractmethod
    def _discard_pending(self) -> int: ...

    @abc.abstractmethod
    def _close(self) -> None: ...


# ---------------------------------------------------------------- pty plumbing


class _StablePty:
    """A pty whose slave is reachable through a symlink that survives re-creation.

    The device closes its own slave fd at once, so reads on the master fail
    with EIO exactly while no host has the port open: that is how the device
    knows a host is there (a CDC-ACM gadget sees the same through DTR).
    """

    def __init__(self, link_path: str | None, name: str) -> None:
        if link_path is None:
            self._tmpdir: str | None = tempfile.mkdtemp(prefix="echodrive-emu-")
            self.link = Path(self._tmpdir) / name
        else:
            self._tmpdir = None
            self.link = Path(link_path)
            if self.link.is_symlink() and not self.link.exists():
                self.link.unlink()  # dangling link left by a killed emulator
            elif self.link.exists() or self.link.is_symlink():
                raise ConfigError(
                    f"--port {link_path}: already exists and is not a serial device; "
                    "give a new path for the emulator's link"
                )
            if not self.link.parent.is_dir():
                raise ConfigError(f"--port {link_path}: folder {self.link.parent} does not exist")
        self.master = -1
        self.open()

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        self.master = master
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(name, tmp)
        os.replace(tmp, self.link)  # atomic re-point: the path is never half-made

    def shut(self) -> None:
        """Remove the link and close the pty (the host's reads fail with EIO)."""
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        if self.master >= 0:
            with contextlib.suppress(OSError):
                os.close(self.master)
        self.master = -1

    def remove(self) -> None:
        self.shut()
        if self._tmpdir is not None:
            with contextlib.suppress(OSError):
                os.rmdir(self._tmpdir)
            self._tmpdir = None


def _readable(fd: int, timeout_s: float) -> bool:
    if fd < 0:
        return False
    ready, _, _ = select.select([fd], [], [], timeout_s)
    return bool(ready)


# ---------------------------------------------------------------- serial


class SerialTransport(DeviceTransport):
    """The serial protocol (COBS frames) on a pty with a stable link, or on an existing port.

    Args:
        injector: Fault injector (byte drops, bit flips, bursts, latency; rxdrop/rxflip).
        port: Where to put the stable link (a new path), an existing serial
            device to open, or None for a link in a fresh temp folder.
        baud: UART rate [bit/s] for pacing and for an existing port.
        pace: Hold every frame for its wire time at ``baud`` (realtime mode).
    """

    kind = "serial"

    def __init__(
        self,
        injector: FaultInjector,
        port: str | None = None,
        baud: int = 115200,
        pace: bool = False,
    ) -> None:
        super().__init__(injector, float(baud) if pace else None)
        self.decoder = FrameDecoder()
        self._pty: _StablePty | None = None
        self._serial = None
        self._rx_pending = b""
        self._host_since: float | None = None  # [monotonic s] the host opened the pty
        if port is not None and _is_char_device(port):
            self._serial = _open_existing(port, baud)
            self._fd = self._serial.fileno()
            self._path = port
        else:
            self._pty = _StablePty(port, "ttyEMU0")
            self._fd = self._pty.master
            self._path = str(self._pty.link)

    @property
    def path(self) -> str:
        return self._path

    def _encode(self, message: Message) -> list[tuple[Any, int]]:
        frame = encode(message)
        if self.injector.spec.tx_bytes_faulty:
            wire = self.injector.corrupt_frame(frame)
        else:
            self.injector.note_clean_frame(frame)
            wire = frame
        return [(wire, len(wire) * UART_BITS_PER_BYTE)]

    def _write(self, unit: bytes) -> None:
        try:
            written = os.write(self._fd, unit)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            raise LinkError(f"device side of {self._path}: write failed: {exc}") from exc
        if written < len(unit):
            # The host is not reading and the pty buffer is full: a UART would
            # lose these bytes too. The tail of the frame is gone, so the host
            # must resynchronise at the next delimiter.
            self.units_dropped_full += 1
            self.injector.wire_truncated()

    def host_present(self) -> bool:
        """A host has the pty open (and has had it for HOST_SETTLE_S); probes the master."""
        if self._pty is None:
            return True  # a real port: the far end cannot be seen
        self._probe()
        return self._host_since is not None and time.monotonic() >= self._host_since + HOST_SETTLE_S

    def _probe(self) -> None:
        """Read what is there; EIO means no host has the slave open."""
        if self._fd < 0:
            return
        try:
            data = os.read(self._fd, _READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            data = b""
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise LinkError(f"device side of {self._path}: read failed: {exc}") from exc
            self._host_since = None
            return
        if self._host_since is None:
            self._host_since = time.monotonic()
            self.host_arrivals += 1
            self.decoder.reset()  # a new host session starts a fresh stream
            self.injector.wire_reset()
        self._rx_pending += data

    def _wait_readable(self, timeout_s: float) -> bool:
        if self._rx_pending:
            return True
        if self._pty is not None and self._host_since is None:
            time.sleep(min(timeout_s, 0.005))  # no host: the master only reports EIO
            self._probe()
        elif _readable(self._fd, timeout_s):
            self._probe()
        return bool(self._rx_pending)

    def _read_bytes(self) -> bytes:
        data, self._rx_pending = self._rx_pending, b""
        return data

    def _read(self) -> list[Message]:
        data = self._read_bytes()
        self._rx_bits += len(data) * UART_BITS_PER_BYTE
        if data and self.injector.spec.rx_bytes_faulty:
            data = self.injector.corrupt_rx(data)
        return self.decoder.feed(data)

    def _discard_pending(self) -> int:
        return len(self._read_bytes())

    def disconnect(self) -> None:
        if self._pty is None:
            raise ConfigError(
                f"disconnect_at needs an emulator-made pty, not the port {self._path}"
            )
        self._pty.shut()
        self._fd = -1
        self._tx.clear()
        self._rx_pending = b""
        self._host_since = None
        self.connected = False

    def reconnect(self) -> None:
        if self._pty is None:
            raise ConfigError(
                f"disconnect_at needs an emulator-made pty, not the port {self._path}"
            )
        self._pty.open()
        self._fd = self._pty.master
        self.decoder.reset()
        self.injector.wire_reset()
        self.connected = True

    def _close(self) -> None:
        if self._pty is not None:
            self._pty.remove()
        if self._serial is not None:
            self._serial.close()
        self._fd = -1

    @property
    def rx_crc_errors(self) -> int:
        return self.decoder.stats.crc_errors

    @property
    def rx_framing_errors(self) -> int:
        s = self.decoder.stats
        return s.frames_dropped - s.crc_errors

    def rx_stats(self) -> dict:
        return self.decoder.stats.to_dict()


def _is_char_device(path: str) -> bool:
    """True for an existing serial device (or a link to one, like /dev/serial/by-id/...)."""
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except OSError:
        return False


def _open_existing(port: str, baud: int):
    """Open a real serial device (e.g. a USB-serial adapter wired to the car computer)."""
    import serial

    try:
        return serial.Serial(port, baudrate=baud, timeout=0, exclusive=True)
    except (serial.SerialException, OSError) as exc:
        raise LinkError(
            f"cannot open {port}: {exc} (is it in use? is your user in the dialout group? "
            "sudo usermod -aG dialout $USER)"
        ) from exc


# ---------------------------------------------------------------- CAN


class CanTransport(DeviceTransport):
    """The CAN protocol (echodrive.dbc frames) on a python-can bus or an slcan pty.

    Faults act per CAN frame: bit flips in the data; a dropped byte loses the
    whole frame (CAN frames arrive whole or not at all); a burst is
    ``burst_len`` frames of random data on the device's IDs.
    """

    kind = "can-virtual"

    def __init__(self, injector: FaultInjector, bitrate: int, pace: bool = False) -> None:
        from echodrive.firmware_bridge.can_codec import CanDecoder, CanEncoder, Node, frame_ids

        super().__init__(injector, float(bitrate) if pace else None)
        self.encoder = CanEncoder(Node.DEVICE)
        self.decoder = CanDecoder(Node.DEVICE)
        self._ids = frame_ids(Node.DEVICE)

    def _encode(self, message: Message) -> list[tuple[Any, int]]:
        import can

        frames = self.encoder.encode(message)
        out: list[tuple[Any, int]] = []
        inj = self.injector
        if inj.spec.tx_bytes_faulty:
            for k, data in enumerate(inj.burst_payloads()):
                garbage = can.Message(
                    arbitration_id=self._ids[k % len(self._ids)], is_extended_id=False, data=data
                )
                out.append((garbage, _can_bits(garbage)))
            kept = []
            damaged = False
            for frame in frames:
                data, dropped, corrupted = inj.corrupt_payload(bytes(frame.data))
                damaged |= corrupted
                if not dropped:
                    frame.data = bytearray(data)
                    kept.append(frame)
            if damaged:  # the host drops the whole message (CRC-8, alive counter, parts)
                inj.counters.frames_undeliverable += 1
            frames = kept
        out.extend((frame, _can_bits(frame)) for frame in frames)
        return out

    def _read(self) -> list[Message]:
        out = []
        for frame in self._recv_frames():
            self._rx_bits += _can_bits(frame)
            message = self.decoder.feed(frame)
            if message is not None:
                out.append(message)
        return out

    def _discard_pending(self) -> int:
        return len(self._recv_frames())

    @abc.abstractmethod
    def _recv_frames(self) -> list[Any]:
        """CAN frames from the host available now (without blocking)."""

    @property
    def rx_crc_errors(self) -> int:
        return self.decoder.stats.crc_errors

    @property
    def rx_framing_errors(self) -> int:
        s = self.decoder.stats
        return s.malformed_frames + s.sequence_errors + s.out_of_range

    def rx_stats(self) -> dict:
        from dataclasses import asdict

        return asdict(self.decoder.stats)


def _can_bits(frame: Any) -> int:
    return CAN_FRAME_OVERHEAD_BITS + 8 * len(frame.data)


class VirtualCanTransport(CanTransport):
    """python-can's in-process ``virtual`` bus: the host opens ``can:virtual:CHANNEL``."""

    kind = "can-virtual"

    def __init__(self, injector: FaultInjector, channel: str, pace: bool = False) -> None:
        import can

        from echodrive.firmware_bridge.can_codec import DEFAULT_BITRATE

        super().__init__(injector, DEFAULT_BITRATE, pace)
        self.channel = channel
        self._bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._rx: deque[Any] = deque()

    @property
    def path(self) -> str:
        return f"virtual:{self.channel}"

    def _write(self, unit: Any) -> None:
        self._bus.send(unit, timeout=0.1)

    def _wait_readable(self, timeout_s: float) -> bool:
        if self._rx:
            return True
        frame = self._bus.recv(timeout=timeout_s)
        if frame is None:
            return False
        self._rx.append(frame)
        return True

    def _recv_frames(self) -> list[Any]:
        frames = list(self._rx)
        self._rx.clear()
        while (frame := self._bus.recv(timeout=0.0)) is not None:
            frames.append(frame)
        return frames

    def _close(self) -> None:
        self._bus.shutdown()


class SlcanTransport(CanTransport):
    """An slcan (Lawicel) USB-CAN adapter on a pty; the host opens ``can:slcan:PATH``."""

    kind = "can-slcan"

    def __init__(
        self, injector: FaultInjector, port: str | None = None, pace: bool = False
    ) -> None:
        from echodrive.firmware_bridge.can_codec import DEFAULT_BITRATE

        super().__init__(injector, DEFAULT_BITRATE, pace)
        self._pty = _StablePty(port, "ttyACM0")
        self._device = self._make_device()
        self._rx_frames: list[Any] = []
        self._was_open = False

    def _make_device(self):
        from echodrive.firmware_bridge.slcan_device import SlcanDevice

        return SlcanDevice(self._pty.master)

    @property
    def path(self) -> str:
        return str(self._pty.link)

    def _write(self, unit: Any) -> None:
        try:
            self._device.send(unit)
        except OSError as exc:
            raise LinkError(f"device side of {self.path}: write failed: {exc}") from exc

    def host_present(self) -> bool:
        """The host has the pty open and has opened the CAN channel (``O``)."""
        self._pump()
        return self._device.is_open and self._device.host_connected

    def _pump(self) -> None:
        """Let the adapter answer the host's commands; keep the frames it parsed."""
        self._rx_frames.extend(self._device.poll(0.0))
        if self._device.is_open and not self._was_open:
            self.host_arrivals += 1
        self._was_open = self._device.is_open

    def _wait_readable(self, timeout_s: float) -> bool:
        if not self._rx_frames:
            if not self._device.host_connected:
                time.sleep(min(timeout_s, 0.005))  # no host: the master only reports EIO
                self._pump()
            elif _readable(self._pty.master, timeout_s):
                self._pump()
        return bool(self._rx_frames)

    def _recv_frames(self) -> list[Any]:
        frames, self._rx_frames = self._rx_frames, []
        return frames

    def disconnect(self) -> None:
        self._pty.shut()
        self._tx.clear()
        self.connected = False

    def reconnect(self) -> None:
        self._pty.open()
        self._device = self._make_device()
        self._rx_frames = []
        self._was_open = False
        self.connected = True

    def _close(self) -> None:
        self._pty.remove()
