"""``nsblab router``: a Zenoh router (a Python session in router mode) joining a lab's machines.

A camera PC, Bluetooth gateway PCs and a control PC run their nodes in client mode with
``connect: [tcp/<router-host>:7447]``; the router routes between them and, when the lab file
configures them, checks user/password against the dictionary file, serves TLS and enforces the
access-control rules. It listens on ``zenoh.listen`` plus ``--listen`` (Zenoh's router default
``tcp/[::]:7447`` when both are empty) and connects only to ``--connect`` (the lab's
``zenoh.connect`` is where *clients* find this router, not where it goes).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Sequence
from typing import TextIO

import zenoh

from nsblab.bus.connection import BusError, open_session
from nsblab.config.schema import Lab
from nsblab.lifecycle import STOP_SIGNALS, stop_on_signals, watch_supervisor

DEFAULT_LISTEN = "tcp/[::]:7447"
# Read-only admin space: the router reads its own resolved listen locators from it.
_ADMIN = {"adminspace": {"enabled": True, "permissions": {"read": True, "write": False}}}


def open_router(lab: Lab, listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Session:
    """A router-mode session for ``lab`` listening on the lab's and the given endpoints."""
    endpoints = [*lab.zenoh.listen, *listen] or [DEFAULT_LISTEN]
    return open_session(
        lab.zenoh,
        node="router",
        mode="router",
        listen=endpoints,
        connect=list(connect),
        replace_endpoints=True,
        extra=_ADMIN,
    )


def locators(session: zenoh.Session) -> list[str]:
    """The endpoints the router really listens on (port 0 resolved), from its admin space."""
    key = f"@/{session.zid()}/router"
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    raise BusError(f"zenoh: the router's admin space {key} did not answer")


def run_router(
    lab: Lab,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    out: TextIO = sys.stdout,
    stop: threading.Event | None = None,
) -> int:
    """Run until a stop signal (or ``stop`` is set, or its supervisor dies); print each
    endpoint, then ``ready``."""
    stop = stop or threading.Event()
    previous = _on_signals(stop)
    watch_supervisor(stop)
    session = open_router(lab, listen, connect)
    try:
        print(f"router {session.zid()} of lab {lab.lab}", file=out)
        for locator in locators(session):
            print(f"listening {locator}", file=out)
        print("ready", file=out, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
        _restore(previous)
    print("stopped", file=out, flush=True)
    return 0


def _on_signals(stop: threading.Event) -> dict[int, object]:
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    stop_on_signals(stop)
    return previous


def _restore(previous: dict[int, object]) -> None:
    for signum, handler in previous.items():
        signal.signal(signum, handler)  # type: ignore[arg-type]
