"""An emulated lab brought up as real processes: what ``nsblab demo`` and the tests stand on.

``EmulatedLab`` writes the run's lab file (the config with its serial links in the run folder
and Zenoh on loopback), opens the hub session the nodes connect to (a Zenoh router, so the
nodes, the monitor and any observer reach one another), starts the node processes under the
supervisor and waits until the lab is up: every node alive, every link up, poses arriving.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from nsblab.bus.messages import MissionCommand, MissionState
from nsblab.bus.session import Bus, BusError
from nsblab.config import deep_merge, resolve_config_path, validate_config
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.system.live import LiveRecorder
from nsblab.system.supervisor import NodeSpec, Supervisor, node_command

LAB_NODES = ("emulator", "vision", "controller", "driver")
READY_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def emulated_lab_file(
    config: str | Path,
    run_dir: Path,
    port: int,
    overrides: dict[str, Any] | None = None,
) -> tuple[Lab, Path]:
    """The lab file of a run: its links in the run folder, Zenoh on loopback through the hub."""
    source = resolve_config_path(config)
    data = yaml.safe_load(source.read_text(encoding="utf-8"))
    data = deep_merge(data, overrides or {})
    links = run_dir / "links"
    robots = [{**r, "link": str(links / f"robot-{r['id']}")} for r in data.get("robots", [])]
    local = {
        "robots": robots,
        # Zenoh peers do not forward between two others: each node listens too, and gossip
        # through the hub meshes them.
        "zenoh": {
            "mode": "peer",
            "listen": ["tcp/127.0.0.1:0"],
            "connect": [f"tcp/127.0.0.1:{port}"],
            "multicast_scouting": False,
        },
    }
    merged = deep_merge(data, local)
    lab = validate_config(merged, source=source.name)
    path = run_dir / "lab.yaml"
    path.write_text(yaml.safe_dump(merged, sort_keys=False), encoding="utf-8")
    return lab, path


class EmulatedLab:
    """The emulated lab of one run folder; a context manager that stops every node on exit."""

    def __init__(
        self,
        run_dir: Path,
        config: str | Path = "paper",
        overrides: dict[str, Any] | None = None,
        nodes: Sequence[str] = LAB_NODES,
        node_args: dict[str, list[str]] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.lab, self.lab_path = emulated_lab_file(config, self.run_dir, self.port, overrides)
        self.nodes = list(nodes)
        self.bus = Bus(
            self.lab, "hub", mode="router", listen=[self.endpoint], replace_endpoints=True
        )
        self.recorder = LiveRecorder(self.lab, self.bus)
        self.alive: set[str] = set()
        self.bus.watch_alive(self._on_alive)
        self._log = (self.run_dir / "nodes.log").open("a", encoding="utf-8")
        extra = node_args or {}
        self.supervisor = Supervisor(
            [NodeSpec(k, node_command(k, str(self.lab_path), extra.get(k, []))) for k in nodes],
            stdout=self._log,
            stderr=self._log,
        )

    def _on_alive(self, node: str, up: bool) -> None:
        if up:
            self.alive.add(node)
        else:
            self.alive.discard(node)

    def start(self, timeout_s: float = READY_TIMEOUT_S) -> EmulatedLab:
        self.supervisor.start()
        self.wait_ready(timeout_s)
        return self

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Every node alive, every robot's link up and poses arriving — or a UserError."""
        deadline = time.monotonic() + timeout_s
        robots = {r.id for r in self.lab.robots}
        need_links = "driver" in self.nodes
        need_poses = "vision" in self.nodes
        while time.monotonic() < deadline:
            self.supervisor.poll()
            if (
                set(self.nodes) <= self.alive
                and (not need_links or self.recorder.links_up() >= robots)
                and (not need_poses or self.recorder.poses_received > 0)
            ):
                return
            time.sleep(0.05)
        raise UserError(
            f"the emulated lab did not come up in {timeout_s:.0f} s "
            f"(nodes alive: {sorted(self.alive)}, links up: {sorted(self.recorder.links_up())}, "
            f"poses: {self.recorder.poses_received}); see {self.run_dir / 'nodes.log'}"
        )

    def mission(self, action: str, **fields: Any) -> MissionState:
        """Send a mission command (start, pause, resume, move_target, state) to the controller."""
        try:
            return self.bus.request(
                self.bus.keys.mission,
                MissionCommand(action=action, by="hub", **fields),
                MissionState,
                timeout_s=5.0,
            )
        except BusError as exc:
            raise UserError(f"mission {action}: {exc}") from exc

    def stop(self) -> dict[str, int | None]:
        codes = self.supervisor.stop()
        self.bus.close()
        self._log.close()
        return codes

    def __enter__(self) -> EmulatedLab:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
