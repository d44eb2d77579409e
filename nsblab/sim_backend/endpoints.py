"""The robot side of an emulated serial link: a pseudo-terminal or a TCP port.

Both give the same small interface to the emulator's per-robot thread: ``read(timeout)`` returns
the bytes that arrived (``b""`` if none), ``write(data)`` sends (or drops, counting nothing is
blocked), ``suspend``/``resume`` model a radio disconnect and ``close`` releases everything. Each
endpoint is used by its one robot thread only.

- pty: the emulator opens the pair, puts the slave in raw mode (no echo, no CR/LF translation)
  and keeps the slave open itself, so a driver may close and reopen it at will. The URL is the
  slave's path, or a symlink to it at the robot's configured ``link`` path. A pty cannot be
  unplugged, so a disconnect is modelled by the emulator as a robot that stops answering and
  discards what it receives; ``suspend``/``resume`` do nothing.
- TCP: one listening socket on the host/port; a new connection replaces the previous one (a
  driver that reconnects after losing its socket is served at once). A disconnect closes the
  connection and the listener, so connecting is refused until it is over.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import tty
from pathlib import Path

from nsblab.errors import UserError


def is_link_path(link: str) -> bool:
    """True for a filesystem path outside /dev, where the emulator puts a symlink to its pty."""
    return "://" not in link and not link.startswith("/dev/")


class PtyEndpoint:
    """A pseudo-terminal whose slave the driver opens; optionally symlinked at ``link_path``."""

    def __init__(self, link_path: str | None = None) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link: Path | None = None
        if link_path is not None:
            try:
                self.link = _symlink(Path(link_path), self.path)
            except UserError:
                self._close_fds()
                raise
        self.url = str(self.link) if self.link is not None else self.path

    def read(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self._master], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""

    def write(self, data: bytes) -> int:
        """Write what the pty buffer takes; a reader that never reads loses the rest."""
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0

    def suspend(self) -> None:
        """A pty cannot be unplugged: the emulator stops answering instead."""

    def resume(self) -> None:
        """Nothing to restore (see ``suspend``)."""

    def close(self) -> None:
        if self.link is not None:
            _unlink_if_ours(self.link, self.path)
            self.link = None
        self._close_fds()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def _symlink(link: Path, target: str) -> Path:
    """Point ``link`` at the pty, creating its directory; an old symlink there is replaced."""
    try:
        link.parent.mkdir(parents=True, exist_ok=True)
        if link.is_symlink():
            link.unlink()
        elif link.exists():
            raise UserError(f"{link}: exists and is not a symlink; cannot link the emulated robot")
        link.symlink_to(target)
    except OSError as exc:
        raise UserError(f"{link}: cannot create the pty symlink: {exc.strerror or exc}") from exc
    return link


def _unlink_if_ours(link: Path, target: str) -> None:
    """Remove the symlink unless another emulator has since taken the path over."""
    with contextlib.suppress(OSError):
        if link.is_symlink() and os.readlink(link) == target:
            link.unlink()


class TcpEndpoint:
    """A TCP port on ``host`` serving one driver connection at a time (port 0: any free port)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host = host
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self.port = port
        self._listen()
        self.url = f"socket://{host}:{self.port}"

    def _listen(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise UserError(
                f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}"
            ) from exc
        sock.listen(1)
        self.port = sock.getsockname()[1]
        self._listener = sock

    def read(self, timeout: float) -> bytes:
        socks = [s for s in (self._listener, self._client) if s is not None]
        if not socks:
            select.select([], [], [], timeout)
            return b""
        ready, _, _ = select.select(socks, [], [], timeout)
        if self._listener is not None and self._listener in ready:
            self._accept()
        if self._client is None or self._client not in ready:
            return b""
        try:
            data = self._client.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._drop_client()
        return data

    def _accept(self) -> None:
        try:
            client, _ = self._listener.accept()
        except OSError:
            return
        self._drop_client()
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client.settimeout(1.0)
        self._client = client

    def write(self, data: bytes) -> int:
        if self._client is None:
            return 0
        try:
            self._client.sendall(data)
        except OSError:  # the driver is gone (or stuck for 1 s); it will reconnect
            self._drop_client()
            return 0
        return len(data)

    def suspend(self) -> None:
        """Unplug: close the connection and stop listening."""
        self._drop_client()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def resume(self) -> None:
        if self._listener is None:
            self._listen()

    def close(self) -> None:
        self.suspend()

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None
