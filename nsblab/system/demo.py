"""``nsblab demo``: the paper's escort mission on the built-in emulated lab, end to end.

Six emulated Kheperas on pseudo-terminals, two virtual cameras, and the vision, controller and
driver nodes as separate processes over Zenoh on loopback — the same processes and code a real
lab runs. The demo process listens as the Zenoh peer the nodes connect to, supervises them,
starts the mission, prints progress, and writes a run folder: ``summary.json`` (the offline
simulation's metrics, measured from the emulator's true world, plus the ``loop`` figures),
``trace.npz`` and the paper's figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import threading
import time
from pathlib import Path
from typing import Any

import yaml

from nsblab.bus.messages import MissionCommand, MissionState
from nsblab.bus.session import Bus, BusError
from nsblab.config import deep_merge, resolve_config_path, validate_config
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.logs import setup_logging
from nsblab.system.live import LiveRecorder
from nsblab.system.supervisor import NodeSpec, Supervisor, node_command

DEMO_NODES = ("emulator", "vision", "controller", "driver")
READY_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_lab(config: str, run_dir: Path, port: int, duration_s: float | None) -> tuple[Lab, Path]:
    """The lab file of this run: the config with its links in the run folder and the bus local."""
    source = resolve_config_path(config)
    data = yaml.safe_load(source.read_text(encoding="utf-8"))
    links = run_dir / "links"
    robots = [{**r, "link": str(links / f"robot-{r['id']}")} for r in data.get("robots", [])]
    overrides: dict[str, Any] = {
        "robots": robots,
        # Zenoh peers do not forward between two others: each node listens too, and gossip
        # through the demo's router meshes them.
        "zenoh": {
            "mode": "peer",
            "listen": ["tcp/127.0.0.1:0"],
            "connect": [f"tcp/127.0.0.1:{port}"],
            "multicast_scouting": False,
        },
    }
    if duration_s is not None:
        overrides["mission"] = {"duration_s": duration_s}
    merged = deep_merge(data, overrides)
    lab = validate_config(merged, source=source.name)
    path = run_dir / "lab.yaml"
    path.write_text(yaml.safe_dump(merged, sort_keys=False), encoding="utf-8")
    return lab, path


def run_demo(args: argparse.Namespace) -> int:
    run_dir = Path(args.out or time.strftime("runs/demo-%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    lab, lab_path = demo_lab(args.config, run_dir, port, args.duration)
    setup_logging("demo", logging.WARNING)
    print(
        f"nsblab demo: lab {lab.lab!r}, {len(lab.robots)} emulated robots, "
        f"{len(lab.cameras)} virtual cameras, run folder {run_dir}"
    )
    bus = Bus(lab, "demo", mode="router", listen=[f"tcp/127.0.0.1:{port}"], replace_endpoints=True)
    recorder = LiveRecorder(lab, bus)
    alive: set[str] = set()
    bus.watch_alive(lambda node, up: alive.add(node) if up else alive.discard(node))
    logs = (run_dir / "nodes.log").open("w", encoding="utf-8")
    specs = [NodeSpec(k, node_command(k, str(lab_path))) for k in DEMO_NODES]
    supervisor = Supervisor(specs, stdout=logs, stderr=logs)
    stop = threading.Event()
    try:
        supervisor.start()
        _wait_ready(lab, supervisor, recorder, alive)
        started = _start_mission(bus)
        print(f"mission started ({started.state}); Ctrl-C stops every robot")
        _follow(lab, supervisor, recorder, stop)
    except KeyboardInterrupt:
        print("interrupted: stopping the robots")
    finally:
        supervisor.stop()
        bus.close()
        logs.close()
    summary = recorder.write_run(run_dir)
    _print_summary(summary, run_dir)
    return 0 if summary.get("done_time_s") is not None else 1


def _wait_ready(lab: Lab, supervisor: Supervisor, recorder: LiveRecorder, alive: set[str]) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    robots = {r.id for r in lab.robots}
    while time.monotonic() < deadline:
        supervisor.poll()
        if (
            set(DEMO_NODES) <= alive
            and recorder.links_up() >= robots
            and recorder.poses_received > 0
        ):
            print(
                f"lab ready: nodes {', '.join(sorted(alive))}; "
                f"{len(robots)} links up; poses arriving"
            )
            return
        time.sleep(0.1)
    raise UserError(
        f"the emulated lab did not come up in {READY_TIMEOUT_S:.0f} s "
        f"(nodes alive: {sorted(alive)}, links up: {sorted(recorder.links_up())}, "
        f"poses: {recorder.poses_received}); see nodes.log in the run folder"
    )


def _start_mission(bus: Bus) -> MissionState:
    try:
        return bus.request(
            bus.keys.mission, MissionCommand(action="start", by="demo"), MissionState, timeout_s=5.0
        )
    except BusError as exc:
        raise UserError(f"cannot start the mission: {exc}") from exc


def _follow(
    lab: Lab, supervisor: Supervisor, recorder: LiveRecorder, stop: threading.Event
) -> None:
    """Print progress once a second until the mission is done or its duration has passed."""
    started = time.monotonic()
    next_print = started
    done_at: float | None = None
    while not stop.is_set():
        supervisor.poll()
        now = time.monotonic()
        if now >= next_print:
            print(recorder.progress_line(now - started), flush=True)
            next_print += 1.0
        if done_at is None and recorder.mission == "done":
            done_at = now
            print("mission done: the target is escorted to its destination")
        if done_at is not None and now - done_at > 1.0:
            return
        if now - started > lab.mission.duration_s:
            print(f"duration of {lab.mission.duration_s:.0f} s reached before the mission ended")
            return
        time.sleep(0.05)


def _print_summary(summary: dict[str, Any], run_dir: Path) -> None:
    loop = summary.get("loop", {})
    lat, jit = loop.get("latency_ms", {}), loop.get("jitter_ms", {})

    def fmt(value: Any, unit: str = "", scale: float = 1.0) -> str:
        return "—" if value is None else f"{value * scale:.3g}{unit}"

    print(
        json.dumps({k: summary.get(k) for k in ("entrapment_time_s", "destination_reached_time_s")})
    )
    print(
        f"max robot speed {fmt(summary.get('max_robot_speed_m_s'), ' cm/s', 100)}, "
        f"min robot distance {fmt(summary.get('min_robot_distance_m'), ' cm', 100)}, "
        f"poses {loop.get('poses_received')} received / {loop.get('poses_lost')} lost, "
        f"latency p99 {fmt(lat.get('p99'), ' ms')}, jitter p99 {fmt(jit.get('p99'), ' ms')}"
    )
    print(f"run folder: {run_dir} (summary.json, trace.npz, figures)")
