"""The lab daemon (``nsblab run``): starts the configured nodes, supervises them, stops safely.

It watches each node twice: its process (a crash is restarted with backoff; a dead driver's
robots are stopped through their links first) and its liveliness token on Zenoh (a node that
vanished from the bus is reported). On SIGHUP, SIGINT, SIGTERM or SIGQUIT it stops the drivers
first — each brings its robots to ``D,0,0`` — and the other nodes after. A node that exits with
a configuration error stops the whole lab the same way, and the daemon exits 2 with its line.

The daemon claims its lab's address on this machine (``nsblab.bus.address``): a second
``nsblab run`` of the same lab is refused, and every other command finds this one's hub.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path
from typing import Any

from nsblab.bus import address
from nsblab.bus.session import Bus
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Lab
from nsblab.driver.stopper import stop_robots
from nsblab.lifecycle import stop_on_signals
from nsblab.logs import event, setup_logging
from nsblab.system.lab import free_port
from nsblab.system.nodes import DAEMON_NODES, parse_kinds
from nsblab.system.runtime import bus_overrides
from nsblab.system.supervisor import NodeSpec, Supervisor, node_command

POLL_S = 0.02  # how often exits are acted on (a dead driver's robots are stopped at once anyway)


def node_specs(
    lab: Lab, config: str, kinds: list[str], bus_args: list[str], mission_state: Path
) -> list[NodeSpec]:
    """The daemon's nodes: a driver knows its robots (stopped through their links if it dies),
    the controller keeps its mission in ``mission_state`` (resumed if it is restarted)."""
    robots = tuple(r.id for r in lab.robots)
    extra = {"controller": ["--mission-state", str(mission_state)]}
    return [
        NodeSpec(
            kind,
            node_command(kind, config, [*bus_args, *extra.get(kind, [])]),
            robots=robots if kind == "driver" else (),
        )
        for kind in kinds
    ]


def fresh_mission_state(lab: Lab) -> Path:
    """Where this run's controller keeps its mission; a new daemon starts a new mission."""
    path = address.runtime_dir() / f"{lab.lab}.mission.json"
    path.unlink(missing_ok=True)
    return path


def forwarded_bus_args(args: argparse.Namespace) -> list[str]:
    out: list[str] = []
    for endpoint in args.connect or []:
        out += ["--connect", endpoint]
    return out


def bus_wiring(lab: Lab, args: argparse.Namespace) -> tuple[dict[str, Any], list[str], str | None]:
    """The daemon's own session overrides, the bus arguments of its nodes, and the loopback
    endpoint the lab's other commands on this machine reach it by (None for a client).

    A lab file that names no endpoint (and no multicast) would leave every node alone on the
    bus; then the daemon is the lab's hub: a router session on a loopback port that every node
    connects to (each also listening, so the peers mesh). Otherwise the daemon's session adds a
    loopback listener of its own for the local commands, unless it is a client (no listening).
    """
    zenoh = lab.zenoh
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if zenoh.mode == "peer" and not (
        zenoh.connect or zenoh.listen or zenoh.multicast_scouting or args.connect or args.listen
    ):
        hub = {"mode": "router", "listen": [endpoint], "replace_endpoints": True}
        return hub, ["--connect", endpoint, "--listen", "tcp/127.0.0.1:0"], endpoint
    overrides = bus_overrides(args)
    if zenoh.mode == "client":
        return overrides, forwarded_bus_args(args), None
    overrides["listen"] = [*overrides["listen"], endpoint]
    return overrides, forwarded_bus_args(args), endpoint


def run_daemon(args: argparse.Namespace) -> int:
    path = resolve_config_path(args.config)
    lab = load_config(path)
    kinds = parse_kinds(args.nodes, DAEMON_NODES)
    log = setup_logging("daemon", args.log_level.upper())
    stop = threading.Event()
    stop_on_signals(stop, lambda signum: event(log, "stop signal", signal=signum))
    overrides, node_bus_args, endpoint = bus_wiring(lab, args)
    claim = address.claim(lab.lab, endpoint, "nsblab run", str(path))
    bus = None
    supervisor = Supervisor(
        node_specs(lab, str(path), kinds, node_bus_args, fresh_mission_state(lab)),
        stop_robots=lambda ids: stop_robots(lab, ids),
    )
    recorder = None
    try:
        bus = Bus(lab, "daemon", **overrides)
        if overrides.get("mode") == "router":
            event(log, "daemon is the lab's hub", endpoint=endpoint)
        bus.watch_alive(
            lambda node, alive: event(log, "node joined" if alive else "node left", node_name=node)
        )
        recorder = start_recorder(lab, bus, args.record)
        event(log, "daemon starting", lab=lab.lab, nodes=",".join(kinds))
        supervisor.start()
        while not stop.wait(POLL_S) and supervisor.failure is None:
            supervisor.poll()
    finally:
        event(log, "daemon stopping: drivers first", logging.WARNING)
        supervisor.stop()
        if recorder is not None:
            event(log, "recording closed", path=args.record, **recorder.close())
        if bus is not None:
            bus.close()
        address.release(claim)
    if supervisor.failure is not None:
        print(f"nsblab run: error: {supervisor.failure.describe()}", file=sys.stderr, flush=True)
        return 2
    return 0


def start_recorder(lab: Lab, bus: Bus, path: str | None):
    """A recording of everything on the lab's bus to ``path`` (None: no recording)."""
    if not path:
        return None
    from nsblab.recording.record import Recorder

    return Recorder(lab, bus, path).start()
