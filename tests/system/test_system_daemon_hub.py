"""``nsblab run`` on a lab file that names no Zenoh endpoint: the daemon becomes the lab's hub,
so its nodes still meet (a lab on one machine needs no Zenoh set-up at all)."""

from __future__ import annotations

import re
import signal
import subprocess
import threading
from pathlib import Path

import yaml

from nsblab.bus.messages import RobotState
from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.system.probe import wait_until
from nsblab.system.supervisor import nsblab_command

HUB_LINE = re.compile(r'msg="daemon is the lab\'s hub" endpoint=(\S+)')


def _lab_file(folder: Path) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text(encoding="utf-8"))
    for robot in data["robots"]:
        robot["link"] = str(folder / "links" / f"robot-{robot['id']}")
    assert "zenoh" not in data or not (data["zenoh"].get("listen") or data["zenoh"].get("connect"))
    path = folder / "lab.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_the_daemon_is_the_hub_of_a_lab_without_endpoints(tmp_path: Path) -> None:
    config = _lab_file(tmp_path)
    daemon = subprocess.Popen(
        nsblab_command("run", "--config", str(config), "--nodes", "emulator,driver"),
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(daemon.stderr), daemon=True).start()
    bus = None
    try:
        endpoint = wait_until(
            lambda: next((m.group(1) for m in map(HUB_LINE.search, lines) if m), None),
            30,
            "the daemon to say where its hub listens",
        )
        lab = load_config(config)
        bus = Bus(lab, "observer", connect=[endpoint], replace_endpoints=True)
        alive: set[str] = set()
        bus.watch_alive(lambda node, up: alive.add(node) if up else alive.discard(node))
        states: dict[int, RobotState] = {}
        bus.subscribe(bus.keys.state_all, RobotState, lambda s, k: states.__setitem__(s.robot, s))
        wait_until(lambda: {"emulator", "driver"} <= alive, 60, "both nodes on the daemon's hub")
        every = {r.id for r in lab.robots}
        wait_until(
            lambda: {i for i, s in states.items() if s.link == "up"} >= every,
            60,
            "the driver to reach every emulated robot through the emulator's ptys",
        )
    finally:
        if bus is not None:
            bus.close()
        daemon.send_signal(signal.SIGTERM)
        code = daemon.wait(timeout=30)
    assert code == 0, "".join(lines[-20:])
