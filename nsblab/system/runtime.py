"""Running one node as a process: config, logging, bus, signals, and a safe shutdown order."""

from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path
from typing import Any

from nsblab.bus.address import names_endpoints, reach_overrides
from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Lab
from nsblab.lifecycle import (
    Node,
    children_normal,
    os_priority,
    stop_on_signals,
    watch_supervisor,
)
from nsblab.logs import event, setup_logging
from nsblab.system.nodes import NODE_KINDS, build_node, node_priority, parse_robot_ids

DRIVERS_GONE_WAIT_S = 0.3  # an orphaned node outlives the drivers this long at most


def bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"connect": list(args.connect or []), "listen": list(args.listen or [])}


def node_bus_overrides(lab: Lab, args: argparse.Namespace) -> dict[str, Any]:
    """A supervised node is told its endpoints; a node started by hand uses the lab file's, or
    finds the running lab's hub as every other command does when the file names none."""
    if args.connect or args.listen:
        return bus_overrides(args)
    return {} if names_endpoints(lab) else reach_overrides(lab)


def run_node(args: argparse.Namespace) -> int:
    """``nsblab node KIND``: build the node, run it until a signal, then shut it down."""
    path = resolve_config_path(args.config)
    lab = load_config(path)
    name = args.name or args.kind
    log = setup_logging(name, args.log_level.upper())
    stop = threading.Event()
    stop_on_signals(stop, lambda signum: event(log, "stop signal", signal=signum))
    parse_robot_ids(args.robots, lab)  # a bad --robots fails before the bus opens
    # Before the bus, so Zenoh's threads inherit the priority.
    priority = (
        "normal (--no-realtime)" if args.no_realtime else os_priority(*node_priority(args.kind))
    )
    event(log, "timing", priority=priority)
    bus = Bus(lab, name, **node_bus_overrides(lab, args))

    def orphaned() -> None:
        event(log, "supervisor gone: stopping", logging.WARNING, kind=args.kind)
        if args.kind != "driver":
            _wait_for_drivers_to_leave(bus)

    watch_supervisor(stop, orphaned)
    node = None
    try:
        node = build_node(args.kind, lab, bus, args, path.parent)
        node.start()
        children_normal()  # the node's threads have the priority; no process it spawns will
        event(log, "node running", kind=args.kind, lab=lab.lab)
        node.run(stop)
    finally:
        # The driver stops its robots here, before the bus (and with it the e-stop) goes away.
        stats = _stop(node, log) if node is not None else {}
        bus.close()
        event(log, "node stopped", kind=args.kind, **stats)
    return 0


def _wait_for_drivers_to_leave(bus: Bus) -> None:
    """With no supervisor to order the stop, the drivers go first: the others wait for them (the
    emulator keeps its world and its truth going) for a short while."""
    deadline = time.monotonic() + DRIVERS_GONE_WAIT_S
    while time.monotonic() < deadline and _a_driver_is_alive(bus):
        time.sleep(0.02)


def _a_driver_is_alive(bus: Bus) -> bool:
    replies = bus.session.liveliness().get(bus.keys.alive_all, timeout=0.05)
    nodes = [bus.keys.node(str(r.ok.key_expr)) for r in replies if r.ok is not None]
    return any(node.startswith("driver") for node in nodes)


def _stop(node: Node, log: logging.Logger) -> dict[str, int]:
    """Stop the node and return its counters; a failing stop is logged, never left to skip the
    bus's close."""
    try:
        node.stop()
    except Exception:
        log.exception("stop of %s failed", type(node).__name__)
    return node.stats()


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
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="run at normal priority (by default the driver asks for SCHED_FIFO and the other "
        "nodes for nice -5, where permitted; see docs/deployment.md)",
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
