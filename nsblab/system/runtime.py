"""Running one node as a process: config, logging, bus, signals, and a safe shutdown order."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Lab
from nsblab.logs import event, setup_logging

NODE_KINDS = ("vision", "controller", "driver", "emulator")


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop``: the node then leaves its loop and shuts down in order."""

    def handler(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"connect": list(args.connect or []), "listen": list(args.listen or [])}


def parse_robot_ids(text: str | None, lab: Lab) -> list[int] | None:
    if not text:
        return None
    ids = [int(part) for part in text.split(",") if part.strip()]
    for robot_id in ids:
        lab.robot(robot_id)  # KeyError names the unknown id
    return ids


def run_node(args: argparse.Namespace) -> int:
    """``nsblab node KIND``: build the node, run it until a signal, then shut it down."""
    path = resolve_config_path(args.config)
    lab = load_config(path)
    name = args.name or args.kind
    log = setup_logging(name, args.log_level.upper())
    stop = threading.Event()
    stop_on_signals(stop)
    bus = Bus(lab, name, **bus_overrides(args))
    node = None
    try:
        node = _build(args.kind, lab, bus, path.parent, args)
        node.start()
        event(log, "node running", kind=args.kind, lab=lab.lab)
        runner = getattr(node, "run", None)
        if runner is not None:
            runner(stop)
        else:
            stop.wait()
    finally:
        # The driver stops its robots here, before the bus (and with it the e-stop) goes away.
        if node is not None:
            _shutdown(node)
        bus.close()
        event(log, "node stopped", kind=args.kind)
    return 0


def _build(kind: str, lab: Lab, bus: Bus, config_dir: Path, args: argparse.Namespace):
    if kind == "driver":
        from nsblab.driver.node import DriverNode

        return DriverNode(lab, bus, parse_robot_ids(args.robots, lab))
    if kind == "controller":
        from nsblab.controller.node import ControllerNode

        return ControllerNode(lab, bus, autostart=args.autostart, mission_state=args.mission_state)
    if kind == "vision":
        from nsblab.vision.node import VisionNode

        return VisionNode(lab, bus, config_dir)
    from nsblab.sim_backend.node import EmulatorNode

    return EmulatorNode(
        lab,
        bus,
        transport="tcp" if args.tcp else "pty",
        base_port=args.tcp,
        seed=args.seed,
        frame_encoding=args.frames,
    )


def _shutdown(node: object) -> None:
    for name in ("shutdown", "stop", "close"):
        method = getattr(node, name, None)
        if method is not None:
            try:
                method()
            except Exception:
                logging.getLogger("nsblab").exception("shutdown of %s failed", type(node).__name__)
            return


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("kind", choices=NODE_KINDS)
    parser.add_argument("--config", default="paper", help="lab file or built-in name")
    parser.add_argument("--name", help="node name (liveliness token); default: the kind")
    parser.add_argument("--robots", help="driver: comma-separated robot ids it owns")
    parser.add_argument("--autostart", action="store_true", help="controller: start the mission")
    parser.add_argument(
        "--mission-state",
        type=Path,
        metavar="FILE",
        help="controller: keep the mission in FILE and resume it from there after a restart "
        "(a missing FILE starts afresh; one it cannot use holds the mission paused)",
    )
    parser.add_argument("--tcp", type=int, help="emulator: TCP ports from this one, not ptys")
    parser.add_argument("--seed", type=int, help="emulator: random seed")
    parser.add_argument(
        "--frames",
        choices=["jpeg", "raw"],
        default="jpeg",
        help="emulator: camera frames as JPEG, or raw BGR (no encode/decode; loopback labs)",
    )
    add_bus_arguments(parser)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="extra Zenoh endpoint to connect to (repeatable)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="extra Zenoh endpoint to listen on (repeatable)",
    )
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning"])
