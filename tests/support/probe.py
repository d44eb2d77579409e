"""Observing a live emulated lab from outside, as the tests and ``bench/system.py`` do.

``Observer`` listens on a session of the lab (the hub) to the emulator's true world
(``sim/truth``), the drivers' robot states, the controller's telemetry and the wheel commands,
and keeps them in arrival order with helpers to ask "was every robot at 0 after t?".
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from nsblab.bus.address import lookup
from nsblab.bus.messages import RobotState, SimTruth, Telemetry, WheelCommand
from nsblab.bus.session import Bus
from nsblab.config import Lab, load_config, resolve_config_path
from nsblab.config.loader import deep_merge
from nsblab.system.supervisor import nsblab_command

# A short escort: the paper's start, the target taken 15 cm instead of 40 cm.
SHORT_MISSION = {"mission": {"waypoints": [{"x": 0.80, "y": 0.95}], "duration_s": 60}}
MOVING_M_S = 0.01  # a robot whose rim speed exceeds this is moving
LISTEN_ANY = "tcp/127.0.0.1:0"


def wait_until(condition: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``condition`` until truthy (returned); TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")


@dataclass(frozen=True)
class TruthSample:
    stamp: float
    wheel_speeds: list[list[float]]
    p_speeds: list[float]
    target: list[float]
    target_moving: bool

    def still(self, robots: list[int], ids: list[int]) -> bool:
        """Whether every robot of ``robots`` (ids, in ``ids`` order) has both wheels at 0."""
        return all(self.wheel_speeds[ids.index(r)] == [0.0, 0.0] for r in robots)

    def moving(self, robot: int, ids: list[int]) -> bool:
        return max(abs(v) for v in self.wheel_speeds[ids.index(robot)]) > MOVING_M_S


class Observer:
    """Everything the tests judge by, as heard on the hub session (with arrival order)."""

    def __init__(self, bus: Bus) -> None:
        self.ids = [r.id for r in bus.lab.robots]
        self._lock = threading.Lock()
        self.truth: list[TruthSample] = []
        self.states: dict[int, list[RobotState]] = {i: [] for i in self.ids}
        self.telemetry: list[Telemetry] = []
        self.commands: list[tuple[float, WheelCommand]] = []
        bus.subscribe(bus.keys.truth, SimTruth, self._on_truth)
        bus.subscribe(bus.keys.state_all, RobotState, self._on_state)
        bus.subscribe(bus.keys.telemetry, Telemetry, self._on_telemetry)
        bus.subscribe(bus.keys.cmd_all, WheelCommand, self._on_command)

    def _on_truth(self, truth: SimTruth, key: str) -> None:
        sample = TruthSample(
            truth.stamp, truth.wheel_speeds, truth.p_speeds, truth.target, truth.target_moving
        )
        with self._lock:
            self.truth.append(sample)

    def _on_state(self, state: RobotState, key: str) -> None:
        with self._lock:
            self.states.setdefault(state.robot, []).append(state)

    def _on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        with self._lock:
            self.telemetry.append(telemetry)

    def _on_command(self, command: WheelCommand, key: str) -> None:
        with self._lock:
            self.commands.append((time.time(), command))

    def truth_since(self, stamp: float) -> list[TruthSample]:
        with self._lock:
            return [t for t in self.truth if t.stamp >= stamp]

    def last_state(self, robot: int) -> RobotState | None:
        with self._lock:
            states = self.states.get(robot) or []
            return states[-1] if states else None

    def telemetry_since(self, stamp: float) -> list[Telemetry]:
        with self._lock:
            return [t for t in self.telemetry if t.stamp >= stamp]

    def commands_since(self, stamp: float) -> list[WheelCommand]:
        with self._lock:
            return [c for t, c in self.commands if t >= stamp]

    def any_moving(self, since: float, robots: list[int] | None = None) -> bool:
        robots = robots or self.ids
        return any(t.moving(r, self.ids) for t in self.truth_since(since) for r in robots)

    def wait_moving(self, timeout_s: float = 30.0) -> None:
        since = time.time()
        wait_until(lambda: self.any_moving(since), timeout_s, "a robot to move")


def child_pids(pid: int) -> list[int]:
    """The direct children of a process (Linux /proc)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def lab_processes(marker: str) -> list[int]:
    """Pids of the ``nsblab`` processes whose command line mentions ``marker`` (a run folder)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            argv = cmdline(int(entry.name))
            if any("nsblab" in a for a in argv) and any(marker in a for a in argv):
                pids.append(int(entry.name))
    return pids


def first_still(seen: Observer, since: float) -> TruthSample | None:
    """The first true-world sample after ``since`` with every wheel of the team at 0."""
    return next((t for t in seen.truth_since(since) if t.still(seen.ids, seen.ids)), None)


class Terminal:
    """A process run as a person runs it: in a pseudo-terminal that is its controlling terminal,
    so closing the terminal (``close``) hangs it up exactly as closing a terminal window does."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        import fcntl
        import pty
        import termios

        self.master, slave = pty.openpty()

        def own_terminal() -> None:
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.process = subprocess.Popen(
            argv,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=env,
            start_new_session=True,
            preexec_fn=own_terminal,
        )
        os.close(slave)
        self._text: list[str] = []
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        import select

        while not self._closing.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self.master, 65536)
            except OSError:
                return
            if not chunk:
                return
            with self._lock:
                self._text.append(chunk.decode("utf-8", "replace"))

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self._text)

    def close(self) -> None:
        """Close the terminal: the kernel hangs up its session (SIGHUP)."""
        self._closing.set()
        self._reader.join()
        os.close(self.master)


@dataclass
class DaemonLab:
    terminal: Terminal
    lab: Lab
    config: Path
    run_dir: Path
    bus: Bus
    seen: Observer

    @classmethod
    def start(cls, run_dir: Path, nodes: str) -> DaemonLab:
        """``nsblab run --nodes NODES`` in a terminal of its own on a lab file without endpoints,
        observed by a listening peer of its hub (gossip meshes it with every node, so it keeps
        hearing the emulator's truth while the daemon and its hub go down); returns once every
        link is up and the truth arrives."""
        config = lab_file_without_endpoints(run_dir)
        terminal = Terminal(nsblab_command("run", "--config", str(config), "--nodes", nodes))
        lab = load_config(config)
        try:
            claim = wait_until(lambda: lookup(lab.lab), 30, "the daemon's claim of its lab")
            bus = Bus(
                lab, "observer", announce=False, connect=[claim.endpoint], listen=[LISTEN_ANY]
            )
        except BaseException:
            terminal.process.kill()
            raise
        daemon = cls(terminal, lab, config, run_dir, bus, Observer(bus))
        wait_until(daemon.links_up, 60, "every link up and the emulator's truth")
        return daemon

    def links_up(self) -> bool:
        states = [self.seen.last_state(i) for i in self.seen.ids]
        return bool(self.seen.truth) and all(s is not None and s.link == "up" for s in states)

    def close(self) -> None:
        if self.terminal.process.poll() is None:
            self.terminal.process.send_signal(signal.SIGTERM)
            self.terminal.process.wait(30)
        self.bus.close()

    def nsblab(self, *args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
        """A command of this lab, as typed in another terminal: ``--config`` and nothing else."""
        argv = nsblab_command(*args[:1], "--config", str(self.config), *args[1:])
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)

    def node_pid(self, kind: str) -> int | None:
        for pid in child_pids(self.terminal.process.pid):
            argv = cmdline(pid)
            if "node" in argv and kind in argv:
                return pid
        return None

    def mission_state(self) -> dict:
        result = self.nsblab("mission", "state")
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout)


# The daemon's tests need robots still driving minutes in, on a slow machine too: the target
# goes back and forth (≈ 2.5 m at 2 cm/s) instead of SHORT_MISSION's 15 cm.
LONG_MISSION = {
    "mission": {
        "waypoints": [{"x": 0.80, "y": y} for y in (0.45, 1.05, 0.45, 1.05)],
        "duration_s": 600,
    }
}


def lab_file_without_endpoints(folder: Path) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text(encoding="utf-8"))
    data = deep_merge(data, LONG_MISSION)
    for robot in data["robots"]:
        robot["link"] = str(folder / "links" / f"robot-{robot['id']}")
    data.pop("zenoh", None)
    path = folder / "lab.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path
