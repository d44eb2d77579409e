"""Child-process supervision for the lab daemon: start nodes, restart crashes, stop in order.

Nodes are ordinary ``nsblab node KIND`` processes. The supervisor restarts a node that exits
unexpectedly with exponential backoff (reset once it has run for a while), and shuts down in
stop order: the drivers first — they bring every robot to ``D,0,0`` on SIGTERM — then the rest.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO

from nsblab.logs import event

log = logging.getLogger("nsblab.daemon")

# Lower stops first: drivers own the robots, so they stop before anything that feeds them.
STOP_ORDER = {"driver": 0, "controller": 1, "vision": 2, "emulator": 3}


@dataclass
class NodeSpec:
    """One supervised node: its kind, the command that runs it, when it stops."""

    kind: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)

    @property
    def stop_order(self) -> int:
        return STOP_ORDER.get(self.kind, 9)


def nsblab_command(*args: str) -> list[str]:
    """``python -m nsblab ARGS`` that cannot pick up a stray ``nsblab`` folder from the cwd."""
    safe_path = ["-P"] if sys.version_info >= (3, 11) else []
    return [sys.executable, *safe_path, "-m", "nsblab", *args]


def node_command(kind: str, config: str, extra: Sequence[str] = ()) -> list[str]:
    return nsblab_command("node", kind, "--config", config, *extra)


@dataclass
class Child:
    spec: NodeSpec
    process: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0


class Supervisor:
    """Runs node processes, restarts the ones that crash, and stops them drivers-first."""

    def __init__(
        self,
        specs: Sequence[NodeSpec],
        backoff_s: float = 0.5,
        backoff_max_s: float = 30.0,
        stable_after_s: float = 30.0,
        stop_timeout_s: float = 5.0,
        on_restart: Callable[[str, int], None] | None = None,
        stdout: IO[str] | None = None,
        stderr: IO[str] | None = None,
    ) -> None:
        self.stdout, self.stderr = stdout, stderr
        self.children = [Child(spec) for spec in specs]
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.stable_after_s = stable_after_s
        self.stop_timeout_s = stop_timeout_s
        self.on_restart = on_restart
        self.stopping = False

    def start(self) -> None:
        for child in sorted(self.children, key=lambda c: -c.spec.stop_order):
            self._spawn(child)

    def pids(self) -> dict[str, int | None]:
        return {c.spec.kind: c.process.pid if c.process else None for c in self.children}

    def poll(self) -> None:
        """Notice exited children and restart them when their backoff has passed."""
        now = time.monotonic()
        for child in self.children:
            if self.stopping:
                return
            if child.process is not None and child.process.poll() is not None:
                code = child.process.returncode
                uptime = now - child.started_at
                if uptime >= self.stable_after_s:
                    child.restarts = 0
                delay = min(self.backoff_s * 2**child.restarts, self.backoff_max_s)
                child.restarts += 1
                child.next_start = now + delay
                child.process = None
                event(
                    log,
                    "node exited",
                    logging.WARNING,
                    node_kind=child.spec.kind,
                    code=code,
                    uptime_s=round(uptime, 2),
                    restart_in_s=round(delay, 2),
                )
            if child.process is None and now >= child.next_start:
                self._spawn(child)
                if self.on_restart is not None and child.restarts:
                    self.on_restart(child.spec.kind, child.restarts)

    def stop(self) -> dict[str, int | None]:
        """Stop every child in stop order; each group gets SIGTERM, then SIGKILL after a timeout."""
        self.stopping = True
        codes: dict[str, int | None] = {}
        for order in sorted({c.spec.stop_order for c in self.children}):
            group = [c for c in self.children if c.spec.stop_order == order and c.process]
            for child in group:
                _signal(child.process, signal.SIGTERM)
            deadline = time.monotonic() + self.stop_timeout_s
            for child in group:
                codes[child.spec.kind] = _wait(child.process, deadline)
                event(log, "node stopped", node_kind=child.spec.kind, code=codes[child.spec.kind])
        return codes

    def _spawn(self, child: Child) -> None:
        env = {**os.environ, **child.spec.env}
        child.process = subprocess.Popen(
            child.spec.argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self.stdout,
            stderr=self.stderr,
        )
        child.started_at = time.monotonic()
        event(
            log,
            "node started",
            node_kind=child.spec.kind,
            pid=child.process.pid,
            restarts=child.restarts,
        )


def _signal(process: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        process.send_signal(sig)


def _wait(process: subprocess.Popen, deadline: float) -> int | None:
    try:
        return process.wait(timeout=max(deadline - time.monotonic(), 0.01))
    except subprocess.TimeoutExpired:
        event(log, "node did not stop in time; killing", logging.ERROR, pid=process.pid)
        process.kill()
        return process.wait()
