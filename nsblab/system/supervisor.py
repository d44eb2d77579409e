"""Child-process supervision for the lab daemon and the demo: start, restart, stop in order.

Nodes are ordinary ``nsblab node KIND`` processes, each in a session of its own, so the signals
of a terminal (Ctrl-C, closing it) reach the supervisor alone and it stops them in order: the
drivers first — they bring every robot to ``D,0,0`` — then the rest. Every child is told the
supervisor's pid (``NSBLAB_SUPERVISOR_PID``) and ends itself if the supervisor dies, even by
SIGKILL.

A child that exits unexpectedly is restarted with exponential backoff (reset once it has run for
a while). A driver that died is first followed by a stop through its robots' links (the firmware
keeps its last speed: a SIGKILLed driver stopped nothing), so its robots are at 0 long before
the new driver is up. A node that exits with a configuration error (exit code 2) is not
restarted: it would fail the same way forever; ``failure`` says which node and its error line.

Each child's output (stdout and stderr, merged) is forwarded line by line to ``output`` (the
supervisor's stderr by default), so its last lines are at hand and a closed terminal never
becomes a child's write error.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO

from nsblab.lifecycle import supervisor_env
from nsblab.logs import event
from nsblab.system.nodes import stop_order

log = logging.getLogger("nsblab.daemon")

EXIT_CONFIG_ERROR = 2  # what `nsblab` returns for a UserError: a restart cannot mend it
TAIL_LINES = 20

RobotStopper = Callable[[Sequence[int]], dict[int, bool]]


@dataclass
class NodeSpec:
    """One supervised node: its kind, the command that runs it, and the robots it drives."""

    kind: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    robots: tuple[int, ...] = ()  # a driver's robots, stopped through their links if it dies

    @property
    def stop_order(self) -> int:
        return stop_order(self.kind)


@dataclass(frozen=True)
class NodeFailure:
    """A node that exited with a configuration error, and what it said last."""

    kind: str
    code: int
    line: str

    def describe(self) -> str:
        return f"node {self.kind} failed (exit {self.code}): {self.line or 'no output'}"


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
    exit_code: int | None = None  # set once the exit is handled (robots stopped, output read)
    tail: deque[str] = field(default_factory=lambda: deque(maxlen=TAIL_LINES))
    threads: list[threading.Thread] = field(default_factory=list)

    def error_line(self) -> str:
        """The child's last ``…: error: …`` line, else its last line."""
        lines = list(self.tail)
        return next((ln for ln in reversed(lines) if ": error:" in ln), lines[-1] if lines else "")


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
        output: IO[str] | None = None,
        stop_robots: RobotStopper | None = None,
    ) -> None:
        self.output = output
        self.children = [Child(spec) for spec in specs]
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.stable_after_s = stable_after_s
        self.stop_timeout_s = stop_timeout_s
        self.on_restart = on_restart
        self.stop_robots = stop_robots
        self.stopping = False
        self.failure: NodeFailure | None = None
        self._write_lock = threading.Lock()

    def start(self) -> None:
        for child in sorted(self.children, key=lambda c: -c.spec.stop_order):
            self._spawn(child)

    def pids(self) -> dict[str, int | None]:
        return {c.spec.kind: c.process.pid if c.process else None for c in self.children}

    def poll(self) -> None:
        """Notice exited children and restart them when their backoff has passed."""
        now = time.monotonic()
        for child in self.children:
            if self.stopping or self.failure is not None:
                return
            if child.process is not None and child.exit_code is not None:
                self._exited(child, now)
            if child.process is None and now >= child.next_start:
                self._spawn(child)
                if self.on_restart is not None and child.restarts:
                    self.on_restart(child.spec.kind, child.restarts)

    def _exited(self, child: Child, now: float) -> None:
        code = child.exit_code
        uptime = now - child.started_at
        child.process = None
        if code == EXIT_CONFIG_ERROR:
            self.failure = NodeFailure(child.spec.kind, code, child.error_line())
            event(
                log,
                "node failed: not restarted",
                logging.ERROR,
                node_kind=child.spec.kind,
                error=self.failure.line,
            )
            return
        if uptime >= self.stable_after_s:
            child.restarts = 0
        delay = min(self.backoff_s * 2**child.restarts, self.backoff_max_s)
        child.restarts += 1
        child.next_start = now + delay
        event(
            log,
            "node exited",
            logging.WARNING,
            node_kind=child.spec.kind,
            code=code,
            uptime_s=round(uptime, 2),
            restart_in_s=round(delay, 2),
        )

    def stop(self) -> dict[str, int | None]:
        """Stop every child in stop order; each group gets SIGTERM, then SIGKILL after a timeout.

        A driver that had to be killed stopped nothing: its robots are stopped through their
        links before the next group goes.
        """
        self.stopping = True
        codes: dict[str, int | None] = {}
        for order in sorted({c.spec.stop_order for c in self.children}):
            group = [c for c in self.children if c.spec.stop_order == order and c.process]
            for child in group:
                _signal(child.process, signal.SIGTERM)
            deadline = time.monotonic() + self.stop_timeout_s
            for child in group:
                codes[child.spec.kind] = _wait(child.process, deadline)
                for thread in child.threads:
                    thread.join(self.stop_timeout_s)
                event(log, "node stopped", node_kind=child.spec.kind, code=codes[child.spec.kind])
        return codes

    # --- one child ---------------------------------------------------------------------------

    def _spawn(self, child: Child) -> None:
        env = {**os.environ, **child.spec.env, **supervisor_env()}
        process = subprocess.Popen(
            child.spec.argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # the terminal's signals are the supervisor's to act on
        )
        child.process, child.exit_code = process, None
        child.started_at = time.monotonic()
        child.threads = [
            threading.Thread(target=self._forward, args=(child, process), daemon=True),
            threading.Thread(target=self._watch, args=(child, process), daemon=True),
        ]
        for thread in child.threads:
            thread.start()
        event(
            log, "node started", node_kind=child.spec.kind, pid=process.pid, restarts=child.restarts
        )

    def _forward(self, child: Child, process: subprocess.Popen) -> None:
        """Copy the child's output to ``output`` line by line, keeping the last lines."""
        assert process.stdout is not None
        for raw in process.stdout:
            line = raw.decode("utf-8", "replace")
            child.tail.append(line.rstrip("\n"))
            self._write(line)

    def _write(self, line: str) -> None:
        stream = self.output or sys.stderr
        with self._write_lock, contextlib.suppress(OSError, ValueError):
            stream.write(line)
            stream.flush()

    def _watch(self, child: Child, process: subprocess.Popen) -> None:
        """Wait for the child's end; a driver's robots are stopped through their links at once."""
        code = process.wait()
        if child.spec.robots and self.stop_robots is not None and (code != 0 or not self.stopping):
            started = time.monotonic()
            confirmed = self.stop_robots(child.spec.robots)
            event(
                log,
                "robots of a stopped driver stopped through their links",
                logging.WARNING,
                node_kind=child.spec.kind,
                code=code,
                confirmed=sum(confirmed.values()),
                robots=len(confirmed),
                took_s=round(time.monotonic() - started, 3),
            )
        if process.stdout is not None:
            child.threads[0].join(1.0)  # its last lines, for the failure report
        child.exit_code = code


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
