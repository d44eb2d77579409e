"""An emulated lab brought up as real processes: what ``nsblab demo`` and the tests stand on.

``EmulatedLab`` writes the run's lab file (the config with its serial links in the run folder
and Zenoh on loopback), opens the hub session the nodes connect to (a Zenoh router, so the
nodes, the monitor and any observer reach one another), starts the node processes under the
supervisor and waits until the lab is up: every node alive, every link up, poses arriving.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import yaml

from nsblab.bus import address
from nsblab.bus.connection import BusError
from nsblab.bus.cpu import (
    cores_report,
    pid_cpu_s,
    pid_wall_s,
    process_cpu_s,
    process_wall_s,
    sample_of,
)
from nsblab.bus.messages import MissionCommand, MissionState
from nsblab.bus.session import Bus
from nsblab.config import deep_merge, resolve_config_path, validate_config
from nsblab.config.loader import read_lab_file
from nsblab.config.schema import Lab
from nsblab.driver.stopper import stop_robots
from nsblab.errors import UserError
from nsblab.experiments.live import LiveRecorder
from nsblab.lifecycle import supervisor_env
from nsblab.system.nodes import EMULATED_LAB_NODES
from nsblab.system.supervisor import NodeSpec, Supervisor, node_command, nsblab_command

READY_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_zenoh(mode: str, endpoint: str) -> dict[str, Any]:
    """The nodes' Zenoh section on loopback: peers meshing through the hub, or clients of it.

    Zenoh peers do not forward between two others: each peer listens too, and gossip through
    the hub meshes them. Clients only connect; the router routes everything.
    """
    if mode == "client":
        return {"mode": "client", "listen": [], "connect": [endpoint], "multicast_scouting": False}
    return {
        "mode": "peer",
        "listen": ["tcp/127.0.0.1:0"],
        "connect": [endpoint],
        "multicast_scouting": False,
    }


def emulated_lab_file(
    config: str | Path,
    run_dir: Path,
    port: int,
    overrides: dict[str, Any] | None = None,
    zenoh: dict[str, Any] | None = None,
) -> tuple[Lab, Path]:
    """The lab file of a run: its links in the run folder, Zenoh on loopback through the hub.

    ``zenoh`` replaces the loopback peer section (e.g. clients of a router with auth and TLS).
    """
    source = resolve_config_path(config)
    data = read_lab_file(source)  # its base, mission file and task files: the copy has none
    data = deep_merge(data, overrides or {})
    links = run_dir / "links"
    robots = [{**r, "link": str(links / f"robot-{r['id']}")} for r in data.get("robots", [])]
    local = {
        "robots": robots,
        "zenoh": zenoh or loopback_zenoh("peer", f"tcp/127.0.0.1:{port}"),
    }
    data.pop("zenoh", None)
    merged = deep_merge(data, local)
    lab = validate_config(merged, source=source.name, base_dir=source.parent)
    if "tasks" in merged.get("controller", {}):
        # Resolved entries: a plug-in's file path made absolute, as the copy lives elsewhere.
        tasks = [t.model_dump(mode="json", exclude_none=True) for t in lab.controller.tasks]
        merged["controller"] = {**merged["controller"], "tasks": tasks}
    path = run_dir / "lab.yaml"
    path.write_text(yaml.safe_dump(merged, sort_keys=False), encoding="utf-8")
    return lab, path


def start_router(lab_path: Path, endpoint: str, log: IO[str]) -> subprocess.Popen:
    """``nsblab router`` on ``endpoint`` as a child process, once it says ``ready``."""
    argv = nsblab_command("router", "--config", str(lab_path), "--listen", endpoint)
    router = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env={**os.environ, **supervisor_env()},
        start_new_session=True,
    )
    assert router.stdout is not None
    for line in router.stdout:
        if line.strip() == "ready":
            return router
    router.wait(5.0)
    raise UserError(f"nsblab router on {endpoint} did not start (exit {router.returncode})")


class EmulatedLab:
    """The emulated lab of one run folder; a context manager that stops every node on exit.

    - ``mode="peer"`` (default): the hub is a router-mode session of this process, the nodes
      are peers that connect to it and mesh.
    - ``mode="client"``: a real ``nsblab router`` process is the hub (on ``scheme``/127.0.0.1,
      e.g. ``tls``), the nodes and this process's session are its clients. ``zenoh`` is merged
      into the nodes' Zenoh section (auth, access control, TLS files), ``node_env`` gives each
      kind its environment (``NSBLAB_ZENOH_USER``/``…_PASSWORD``) and ``hub_overrides`` the
      observer session's arguments (``user=``, ``password=``).
    - ``via_daemon=True``: one ``nsblab run --nodes …`` process starts and supervises the nodes
      (what a lab machine runs under systemd) instead of this process's supervisor; the daemon
      then claims the lab's address, otherwise this process does (as ``owner``), so the lab's
      commands on this machine reach it by its name alone.
    - ``claim=False``: nobody claims the address; the lab is reached through its lab file's
      endpoints (an emulator standing in for a lab's hardware, which ``nsblab check`` or a later
      ``nsblab run`` of the same lab file then uses).
    """

    def __init__(
        self,
        run_dir: Path,
        config: str | Path = "paper",
        overrides: dict[str, Any] | None = None,
        nodes: Sequence[str] = EMULATED_LAB_NODES,
        node_args: dict[str, list[str]] | None = None,
        *,
        mode: str = "peer",
        scheme: str = "tcp",
        zenoh: dict[str, Any] | None = None,
        node_env: dict[str, dict[str, str]] | None = None,
        hub_overrides: dict[str, Any] | None = None,
        via_daemon: bool = False,
        owner: str = "emulated lab",
        claim: bool = True,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        self.mode = mode
        section = deep_merge(loopback_zenoh(mode, self.endpoint), zenoh or {})
        self.lab, self.lab_path = emulated_lab_file(
            config, self.run_dir, self.port, overrides, section
        )
        self.nodes = list(nodes)
        self.claim = (
            None
            if via_daemon or not claim
            else address.claim(self.lab.lab, self.endpoint, owner, str(self.lab_path))
        )
        self._log = (self.run_dir / "nodes.log").open("a", encoding="utf-8")
        self.router: subprocess.Popen | None = None
        if mode == "client":
            self.router = start_router(self.lab_path, self.endpoint, self._log)
            self.bus = Bus(self.lab, "hub", **(hub_overrides or {}))
        else:
            self.bus = Bus(
                self.lab, "hub", mode="router", listen=[self.endpoint], replace_endpoints=True
            )
        self.recorder = LiveRecorder(self.lab, self.bus)
        self.alive: set[str] = set()
        self._cpu_start: dict[str, tuple[float, float]] | None = None
        self.bus.watch_alive(self._on_alive)
        self.supervisor = Supervisor(
            self._specs(node_args or {}, node_env or {}, via_daemon),
            output=self._log,
            stop_timeout_s=20.0 if via_daemon else 5.0,
            stop_robots=lambda ids: stop_robots(self.lab, ids),
        )

    def _specs(
        self, node_args: dict[str, list[str]], node_env: dict[str, dict[str, str]], daemon: bool
    ) -> list[NodeSpec]:
        config = str(self.lab_path)
        if daemon:
            argv = nsblab_command("run", "--config", config, "--nodes", ",".join(self.nodes))
            return [NodeSpec("daemon", argv, node_env.get("daemon", {}))]
        robots = tuple(r.id for r in self.lab.robots)
        mission_state = self.run_dir / "mission.json"
        mission_state.unlink(missing_ok=True)
        node_args = {
            **node_args,
            "controller": [*node_args.get("controller", []), "--mission-state", str(mission_state)],
        }
        return [
            NodeSpec(
                k,
                node_command(k, config, node_args.get(k, [])),
                node_env.get(k, {}),
                robots=robots if k == "driver" else (),
            )
            for k in self.nodes
        ]

    def _on_alive(self, node: str, up: bool) -> None:
        if up:
            self.alive.add(node)
        else:
            self.alive.discard(node)

    def start(
        self, timeout_s: float = READY_TIMEOUT_S, abort: threading.Event | None = None
    ) -> EmulatedLab:
        self.supervisor.start()
        self.wait_ready(timeout_s, abort)
        return self

    def wait_ready(
        self, timeout_s: float = READY_TIMEOUT_S, abort: threading.Event | None = None
    ) -> bool:
        """Every node alive, every robot's link up and poses arriving — or a UserError at once
        when a node fails with a configuration error. False if ``abort`` was set first."""
        deadline = time.monotonic() + timeout_s
        robots = {r.id for r in self.lab.robots}
        need_links = "driver" in self.nodes
        need_poses = "vision" in self.nodes
        while time.monotonic() < deadline:
            if abort is not None and abort.is_set():
                return False
            self.supervisor.poll()
            if self.supervisor.failure is not None:
                raise UserError(self.supervisor.failure.describe())
            if (
                set(self.nodes) <= self.alive
                and (not need_links or self.recorder.links_up() >= robots)
                and (not need_poses or self.recorder.poses_received > 0)
            ):
                return True
            time.sleep(0.05)
        raise UserError(
            f"the emulated lab did not come up in {timeout_s:.0f} s "
            f"(nodes alive: {sorted(self.alive)}, links up: {sorted(self.recorder.links_up())}, "
            f"poses: {self.recorder.poses_received}); see {self.run_dir / 'nodes.log'}"
        )

    def mission(self, action: str, **fields: Any) -> MissionState:
        """Send a mission command (start, pause, resume, move_target, state) to the controller."""
        try:
            state = self.bus.request(
                self.bus.keys.mission,
                MissionCommand(action=action, by="hub", **fields),
                MissionState,
                timeout_s=5.0,
            )
        except BusError as exc:
            raise UserError(f"mission {action}: {exc}") from exc
        if action == "start" and state.accepted and self._cpu_start is None:
            self._cpu_start = self.cpu_sample()  # the steady part: start-up is behind us
        return state

    def cpu_sample(self, timeout_s: float = 1.0) -> dict[str, tuple[float, float]]:
        """(cpu_s, wall_s) of every process of the lab now (``nsblab.bus.cpu``): each node
        that answers ``node/*/stats`` with its helper processes, this process (``hub``: the
        supervisor, the hub session, the recorder) and the router process if there is one."""
        sample = sample_of(self.bus.all_stats(timeout_s))
        sample[self.bus.node] = (process_cpu_s(), process_wall_s())
        if self.router is not None:
            cpu, wall = pid_cpu_s(self.router.pid), pid_wall_s(self.router.pid)
            if cpu is not None and wall is not None:
                sample["router"] = (cpu, wall)
        return sample

    def measure_cpu(self) -> dict | None:
        """The lab's cores per node from the mission's start to now, kept as the recorder's
        ``cpu_cores`` (``loop.cpu_cores`` of summary.json); None before a mission started."""
        if self._cpu_start is not None and self.recorder.cpu_cores is None:
            self.recorder.cpu_cores = cores_report(self._cpu_start, self.cpu_sample())
        return self.recorder.cpu_cores

    def stop(self) -> dict[str, int | None]:
        if not self.supervisor.stopping:
            with contextlib.suppress(Exception):  # a figure; never in the way of the stop
                self.measure_cpu()
        codes = self.supervisor.stop()
        self.bus.close()
        if self.router is not None:
            self.router.terminate()
            codes["router"] = self.router.wait(10.0)
        if self.claim is not None:
            address.release(self.claim)
        with contextlib.suppress(ValueError):
            self._log.close()
        return codes

    def __enter__(self) -> EmulatedLab:
        try:
            return self.start()
        except BaseException:  # a lab that did not come up must not keep running (no __exit__)
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()
