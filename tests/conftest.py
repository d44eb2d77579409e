"""Shared test set-up: single-threaded BLAS (2-core CI), the built-in lab config, the test PKI,
and the emulator fixtures the driver and emulator tests share:

    def test_x(emulator, serial_link, exchange):
        emu = emulator({"robot_defaults": {"emulation": {"ir_noise": 0}}}, "tcp", robots=2)
        port = serial_link(emu.urls[1])
        assert exchange(port, b"B\\r") == b"b,5.02,5.01\\r\\n"

``emulator(lab_or_overrides=None, transport="pty", *, robots=None, **kwargs)`` starts an
``Emulator`` on the paper lab (or the ``Lab`` given, or the paper lab deep-merged with an
overrides mapping; ``robots=N`` resizes the team) and stops it after the test. Unless told
otherwise it makes no symlinks (``make_links=False``), so tests never touch the paths of a
running ``nsblab emulate``.
"""

from __future__ import annotations

import gc
import os
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
# Labs the tests start claim their names here, never beside a developer's running demo.
os.environ["NSBLAB_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="nsblab-test-runtime-")
# The labs' virtual-camera fits are cached for this run only, never in the user's cache.
os.environ["NSBLAB_CACHE_DIR"] = tempfile.mkdtemp(prefix="nsblab-test-cache-")

from collections.abc import Callable, Iterator
from typing import Any

import pytest
import serial

from nsblab.config import Lab, load_config
from nsblab.sim_backend.emulate_command import resize_team
from nsblab.sim_backend.emulator import Emulator
from tests.support.pki import make_pki


@pytest.fixture(scope="module", autouse=True)
def _short_collections(request: pytest.FixtureRequest) -> None:
    """Before a module of live tests, everything the run made so far is collected once and
    frozen: after a few hundred tests the pytest process holds ~200 000 objects, and a full
    collection of them holds the interpreter lock ~0.1 s — in the process that hosts the lab's
    hub, recorder and in-process cameras, a stall of the lab the tests would measure."""
    if request.node.get_closest_marker("slow") is None:
        return
    gc.unfreeze()
    gc.collect()
    gc.freeze()


@pytest.fixture
def paper_lab() -> Lab:
    return load_config("paper")


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, str]]:
    """The lab's PKI and an unrelated one (a client trusting the wrong CA)."""
    folder = tmp_path_factory.mktemp("pki")
    return {"lab": make_pki(folder, "lab"), "other": make_pki(folder, "other")}


REPLY_TIMEOUT_S = 2.0  # generous: the CI machine is shared; a missing reply still ends the test


def make_lab(
    lab_or_overrides: Lab | dict[str, Any] | None = None, robots: int | None = None
) -> Lab:
    """The paper lab, a given Lab, or the paper lab with overrides; optionally resized."""
    if isinstance(lab_or_overrides, Lab):
        lab = lab_or_overrides
    else:
        lab = load_config("paper", overrides=lab_or_overrides or None)
    return resize_team(lab, robots) if robots is not None else lab


@pytest.fixture
def emulator() -> Iterator[Callable[..., Emulator]]:
    started: list[Emulator] = []

    def start(
        lab_or_overrides: Lab | dict[str, Any] | None = None,
        transport: str = "pty",
        *,
        robots: int | None = None,
        **kwargs: Any,
    ) -> Emulator:
        kwargs.setdefault("make_links", False)
        emu = Emulator(make_lab(lab_or_overrides, robots), transport=transport, **kwargs)
        started.append(emu)
        return emu.start()

    yield start
    for emu in started:
        emu.stop()


@pytest.fixture
def serial_link() -> Iterator[Callable[..., serial.SerialBase]]:
    """Factory: open a pyserial URL (pty path or socket://), closed after the test."""
    opened: list[serial.SerialBase] = []

    def open_url(url: str, timeout: float = REPLY_TIMEOUT_S) -> serial.SerialBase:
        port = serial.serial_for_url(url, timeout=timeout, stopbits=serial.STOPBITS_TWO)
        opened.append(port)
        port.reset_input_buffer()
        return port

    yield open_url
    for port in opened:
        _close_now(port)


def _close_now(port: serial.SerialBase) -> None:
    """Close a port; a socket:// one without pyserial's 0.3 s pause "for quick reconnects"
    (its close() sleeps while the port is open; a test's teardown never reconnects)."""
    sock = getattr(port, "_socket", None)
    if port.is_open and sock is not None:
        sock.close()
        port._socket, port.is_open = None, False
    port.close()


@pytest.fixture
def exchange() -> Callable[[serial.SerialBase, bytes], bytes]:
    """Send raw request bytes and read one reply line (b"" if none came within the timeout)."""

    def send(port: serial.SerialBase, request: bytes) -> bytes:
        port.write(request)
        port.flush()
        return port.read_until(b"\n")

    return send
