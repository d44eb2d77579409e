"""Fixtures of the bus tests: loopback endpoints, labs with their own key space, sessions that
are always closed, bounded waits, and TLS certificates generated per test session."""

from __future__ import annotations

import socket
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from nsblab.bus import Bus
from nsblab.config import Lab, load_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> Callable[..., str]:
    """``endpoint()`` → ``tcp/127.0.0.1:<a port free right now>`` (``proto``/``host`` optional)."""

    def make(proto: str = "tcp", host: str = "127.0.0.1") -> str:
        return f"{proto}/{host}:{_free_port()}"

    return make


def _wait_for(condition: Callable[[], Any], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return bool(condition())
        time.sleep(0.005)
    return True


@pytest.fixture
def wait_for() -> Callable[..., bool]:
    """``wait_for(condition, timeout=5)``: poll until true or the timeout; the last truth value."""
    return _wait_for


@pytest.fixture
def make_lab() -> Callable[..., Lab]:
    """The paper lab under a fresh lab name (its own key space), with a zenoh section."""
    name = f"t{uuid.uuid4().hex[:10]}"

    def make(**zenoh: Any) -> Lab:
        return load_config("paper", overrides={"lab": name, "zenoh": zenoh})

    return make


@pytest.fixture
def closing() -> Iterator[Callable[[Any], Any]]:
    """Register a Bus or zenoh.Session to be closed at teardown (newest first)."""
    opened: list[Any] = []

    def register(thing: Any) -> Any:
        opened.append(thing)
        return thing

    yield register
    for thing in reversed(opened):
        thing.close()


@pytest.fixture
def open_bus(closing: Callable[[Any], Any]) -> Callable[..., Bus]:
    def make(lab: Lab, node: str, **overrides: Any) -> Bus:
        return closing(Bus(lab, node, **overrides))

    return make
