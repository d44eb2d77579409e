"""The serial transport to one robot: any pyserial URL, line reads with a deadline, up/down.

The same code opens a Bluetooth SPP device (``/dev/rfcomm0``), a USB adapter (``/dev/ttyUSB0``),
an emulator's pseudo-terminal or TCP port (``socket://127.0.0.1:PORT``) and ``loop://``: the
protocol (``protocol.py``) never sees which one it is. Line settings are the Khepera's: 8 data
bits, no parity, 2 stop bits, no flow control; the baud rate is cosmetic on Bluetooth and
ignored by sockets.

The link knows whether it is *up*. Whoever uses it marks it down when it stops answering or an
I/O call fails; reopening then follows an exponential backoff, ``backoff_initial_s · 2^k`` capped
at ``backoff_max_s``, so a robot out of Bluetooth range is not hammered with connects.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
from collections.abc import Callable

import serial
from serial.serialposix import Serial as PosixSerial

from nsblab.errors import UserError

DEFAULT_BAUD = 115200
MAX_LINE_BYTES = 256  # a Khepera reply is < 60 bytes; anything longer is noise
_POLL_S = 0.0005  # fallback polling step for URLs without a file descriptor (loop://)


class LinkError(Exception):
    """A transport failure, naming the robot and the URL."""

    def __init__(self, name: str, url: str, what: str) -> None:
        super().__init__(f"{name} at {url}: {what}")
        self.name, self.url, self.what = name, url, what


class PortOpenError(LinkError, UserError):
    """The port cannot be opened (no such device, refused connection, already in use)."""


class LinkIOError(LinkError):
    """A read or write failed on an open port (device gone, socket closed)."""


class Link:
    """One robot's serial line.

    ``name`` (e.g. ``"robot 3"``) and ``url`` appear in every error. Not thread-safe by itself:
    the robot client serialises its exchanges with its own lock.
    """

    def __init__(
        self,
        url: str,
        *,
        name: str = "robot",
        baud: int = DEFAULT_BAUD,
        write_timeout_s: float = 0.5,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.url = url
        self.name = name
        self.baud = baud
        self.write_timeout_s = write_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self._clock = clock
        self._port: serial.SerialBase | None = None
        self._fd: int | None = None
        self._direct = False  # a POSIX device or pty: read and write its descriptor directly
        self._buffer = bytearray()
        self._up = False
        self._backoff_s = backoff_initial_s
        self._next_open_at = 0.0
        self.down_reason = "not opened"
        self.opens = 0  # successful opens, the first one included

    # --- state --------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._port is not None

    @property
    def up(self) -> bool:
        """Open and not marked down since the last successful exchange."""
        return self._up and self._port is not None

    def mark_up(self) -> None:
        self._up = True
        self._backoff_s = self.backoff_initial_s
        self.down_reason = ""

    def mark_down(self, reason: str) -> None:
        """Close the port and schedule the next reopen after the current backoff."""
        self._up = False
        self.down_reason = reason
        self.close()
        self._next_open_at = self._clock() + self._backoff_s
        self._backoff_s = min(2 * self._backoff_s, self.backoff_max_s)

    def seconds_to_reopen(self) -> float:
        """Time until the backoff allows the next open attempt (0 when allowed now)."""
        return max(0.0, self._next_open_at - self._clock())

    # --- open / close -------------------------------------------------------------------

    def open(self) -> None:
        """Open the URL with the protocol's line settings; raise :class:`PortOpenError`."""
        self.close()
        try:
            port = serial.serial_for_url(self.url, do_not_open=True)
            port.baudrate = self.baud
            port.bytesize = serial.EIGHTBITS
            port.parity = serial.PARITY_NONE
            port.stopbits = serial.STOPBITS_TWO
            port.xonxoff = port.rtscts = port.dsrdtr = False
            port.timeout = 0  # reads never block: the deadline is kept by _wait_readable
            port.write_timeout = self.write_timeout_s
            if isinstance(port, serial.Serial):
                port.exclusive = True  # two drivers on one robot would steal each other's replies
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortOpenError(self.name, self.url, f"cannot open port: {exc}") from exc
        _no_delay(port)
        self._port = port
        self._fd = _fileno(port)
        # pyserial's read and write add selects and timeout objects to each call (~35 µs an
        # exchange, of the driver's ~60 µs of I/O); its fd is non-blocking, so os calls do.
        self._direct = isinstance(port, PosixSerial) and self._fd is not None
        self._buffer.clear()
        self.opens += 1

    def close(self) -> None:
        port, self._port, self._fd = self._port, None, None
        self._direct = False
        self._up = False
        if port is not None:
            # Closing a vanished device can fail: there is nothing left to release then.
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    # --- I/O ----------------------------------------------------------------------------

    def write(self, data: bytes) -> None:
        port = self._require_open()
        if self._direct:
            written = self._write_direct(data)
            if written == len(data):
                return
            data = data[written:]  # the rest through pyserial, which waits for room
        try:
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise LinkIOError(self.name, self.url, f"link lost on write: {exc}") from exc

    def flush_input(self) -> bytes:
        """Discard everything already received and return it (a late reply, a banner…)."""
        stale = bytes(self._buffer)
        self._buffer.clear()
        while chunk := self._read_available():
            stale += chunk
        return stale

    def read_line(self, deadline: float) -> bytes | None:
        r"""The next line *with* its ``\n``, or None if none is complete by ``deadline``.

        The terminator is kept so the caller can insist on the reply framing ``\r\n``: a line
        whose ``\r`` was corrupted must not pass for a good one. An overlong run of bytes
        without ``\n`` is returned as it is, for the caller to reject.
        """
        while True:
            line = self._pop_line()
            if line is not None:
                return line
            remaining = deadline - self._clock()
            if remaining <= 0 or not self._wait_readable(remaining):
                return None
            self._buffer += self._read_available(ready=True)

    def _pop_line(self) -> bytes | None:
        end = self._buffer.find(b"\n") + 1
        if not end and len(self._buffer) >= MAX_LINE_BYTES:
            end = len(self._buffer)
        if not end:
            return None
        line = bytes(self._buffer[:end])
        del self._buffer[:end]
        return line

    def _wait_readable(self, timeout: float) -> bool:
        port = self._require_open()
        if self._fd is not None:
            try:
                ready, _, _ = select.select([self._fd], [], [], timeout)
            except (OSError, ValueError) as exc:
                raise LinkIOError(self.name, self.url, f"link lost: {exc}") from exc
            return bool(ready)
        end = self._clock() + timeout
        while not self._in_waiting(port):
            if self._clock() >= end:
                return False
            time.sleep(_POLL_S)
        return True

    def _write_direct(self, data: bytes) -> int:
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            raise LinkIOError(self.name, self.url, f"link lost on write: {exc}") from exc

    def _read_available(self, ready: bool = False) -> bytes:
        port = self._require_open()
        if self._direct:
            return self._read_direct(ready)
        try:
            return port.read(4096)  # timeout 0: whatever has arrived, possibly nothing
        except (serial.SerialException, OSError) as exc:
            raise LinkIOError(self.name, self.url, f"link lost on read: {exc}") from exc

    def _read_direct(self, ready: bool) -> bytes:
        """What has arrived; ``ready``: a select just said so. The raw tty reads as empty both
        when nothing came and when the device vanished: only readiness tells them apart."""
        try:
            if not ready and not select.select([self._fd], [], [], 0)[0]:
                return b""
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return b""
        except (OSError, ValueError) as exc:
            raise LinkIOError(self.name, self.url, f"link lost on read: {exc}") from exc
        if not data:  # readable yet empty: the device is gone (as pyserial reports it)
            raise LinkIOError(self.name, self.url, "link lost on read: device returned no data")
        return data

    def _in_waiting(self, port: serial.SerialBase) -> bool:
        try:
            return port.in_waiting > 0
        except (serial.SerialException, OSError) as exc:
            raise LinkIOError(self.name, self.url, f"link lost on read: {exc}") from exc

    def _require_open(self) -> serial.SerialBase:
        if self._port is None:
            raise LinkIOError(self.name, self.url, f"port is closed ({self.down_reason})")
        return self._port


def _fileno(port: serial.SerialBase) -> int | None:
    """The descriptor to select on, when the URL handler has one (devices, ptys, sockets)."""
    try:
        return port.fileno()
    except (AttributeError, NotImplementedError, serial.SerialException, OSError):
        return None


def _no_delay(port: serial.SerialBase) -> None:
    """Send each request at once on a socket:// link (pyserial leaves Nagle's algorithm on)."""
    sock = getattr(port, "_socket", None)
    if isinstance(sock, socket.socket):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
