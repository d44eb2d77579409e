"""The lab daemon (``nsblab run``): starts the configured nodes, supervises them, stops safely.

It watches each node twice: its process (a crash is restarted with backoff) and its liveliness
token on Zenoh (a node that vanished from the bus is reported). On SIGINT or SIGTERM it stops
the drivers first — each brings its robots to ``D,0,0`` — and the other nodes after.
"""

from __future__ import annotations

import argparse
import logging
import threading
from typing import Any

from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.logs import event, setup_logging
from nsblab.system.lab import free_port
from nsblab.system.runtime import NODE_KINDS, bus_overrides, stop_on_signals
from nsblab.system.supervisor import NodeSpec, Supervisor, node_command

DEFAULT_NODES = ("vision", "controller", "driver")


def node_specs(config: str, kinds: list[str], bus_args: list[str]) -> list[NodeSpec]:
    return [NodeSpec(kind, node_command(kind, config, bus_args)) for kind in kinds]


def parse_nodes(text: str | None) -> list[str]:
    kinds = [k.strip() for k in text.split(",")] if text else list(DEFAULT_NODES)
    unknown = [k for k in kinds if k not in NODE_KINDS]
    if unknown or not kinds:
        raise UserError(f"--nodes: unknown node kind(s) {unknown}; known: {', '.join(NODE_KINDS)}")
    return kinds


def forwarded_bus_args(args: argparse.Namespace) -> list[str]:
    out: list[str] = []
    for endpoint in args.connect or []:
        out += ["--connect", endpoint]
    return out


def bus_wiring(lab: Lab, args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    """The daemon's own session overrides and the bus arguments of its nodes.

    A lab file that names no endpoint (and no multicast) would leave every node alone on the
    bus; then the daemon is the lab's hub: a router session on a loopback port that every node
    connects to (each also listening, so the peers mesh).
    """
    zenoh = lab.zenoh
    if zenoh.mode == "peer" and not (
        zenoh.connect or zenoh.listen or zenoh.multicast_scouting or args.connect or args.listen
    ):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        hub = {"mode": "router", "listen": [endpoint], "replace_endpoints": True}
        return hub, ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0"]
    return bus_overrides(args), forwarded_bus_args(args)


def run_daemon(args: argparse.Namespace) -> int:
    path = resolve_config_path(args.config)
    lab = load_config(path)
    kinds = parse_nodes(args.nodes)
    log = setup_logging("daemon", args.log_level.upper())
    stop = threading.Event()
    stop_on_signals(stop)
    overrides, node_bus_args = bus_wiring(lab, args)
    bus = Bus(lab, "daemon", **overrides)
    if overrides.get("mode") == "router":
        event(log, "daemon is the lab's hub", endpoint=overrides["listen"][0])
    bus.watch_alive(
        lambda node, alive: event(log, "node joined" if alive else "node left", node_name=node)
    )
    supervisor = Supervisor(node_specs(str(path), kinds, node_bus_args))
    recorder = start_recorder(lab, bus, args.record)
    event(log, "daemon starting", lab=lab.lab, nodes=",".join(kinds))
    try:
        supervisor.start()
        while not stop.wait(0.2):
            supervisor.poll()
    finally:
        event(log, "daemon stopping: drivers first", logging.WARNING)
        supervisor.stop()
        if recorder is not None:
            event(log, "recording closed", path=args.record, **recorder.close())
        bus.close()
    return 0


def start_recorder(lab: Lab, bus: Bus, path: str | None):
    """A recording of everything on the lab's bus to ``path`` (None: no recording)."""
    if not path:
        return None
    from nsblab.recording.record import Recorder

    return Recorder(lab, bus, path).start()
