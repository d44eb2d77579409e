"""``nsblab monitor``: the live dashboard, or a snapshot / JSON lines where no terminal is.

Heavy modules (Zenoh, textual) are imported inside the command: every ``nsblab`` start imports
every command module.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from nsblab.errors import UserError

if TYPE_CHECKING:
    from nsblab.monitor.client import MonitorClient

ONCE_LISTEN_S = 2.0
JSON_PERIOD_S = 1.0
PIPE_WIDTH = 160  # rich's 80 columns squeeze the robot table when stdout is not a terminal


def register(subparsers: argparse._SubParsersAction) -> None:
    monitor = subparsers.add_parser(
        "monitor",
        help="live terminal dashboard of a lab (or --once / --json without a terminal)",
        description="Watch a lab over Zenoh: mission, e-stop, nodes, one row per robot (pose, "
        "age, rate, command, link, IR), cameras, controller timing and tasks, alerts. Keys: "
        "e/space e-stop, r reset, p pause/resume, s start, Enter robot detail, q quit. Reaches "
        "the lab that 'nsblab run' or 'nsblab demo' runs on this machine with the same --config, "
        "else the lab file's endpoints; --once and --json exit 1 when no node of the lab answers.",
    )
    monitor.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    monitor.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )
    monitor.add_argument(
        "--once", action="store_true", help=f"print one snapshot after {ONCE_LISTEN_S:g} s"
    )
    monitor.add_argument(
        "--json", action="store_true", help="one JSON line a second (with --once: one line)"
    )
    monitor.add_argument(
        "--stale-frames",
        type=_positive_int,
        metavar="N",
        help="a pose older than N periods is stale (default: vision.missing_after_frames)",
    )
    monitor.add_argument(
        "--duration", type=float, metavar="S", help="with --json: stop after S seconds"
    )
    monitor.set_defaults(func=_monitor)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _monitor(args: argparse.Namespace) -> int:
    from nsblab.config import load_config
    from nsblab.monitor.client import MonitorClient

    lab = load_config(args.config)
    if not (args.once or args.json) and not sys.stdout.isatty():
        raise UserError("no terminal to draw on: use --once or --json")
    with MonitorClient(lab, connect=args.connect, stale_frames=args.stale_frames) as client:
        if args.once:
            return _once(client, args.connect, as_json=args.json)
        if args.json:
            return _json_lines(client, args.connect, args.duration)
        from nsblab.monitor.app import MonitorApp

        MonitorApp(client).run()
    return 0


def _nobody_answers(client: MonitorClient, connect: list[str]) -> int:
    from nsblab.bus.address import reach_description

    lab = client.lab
    print(
        f"nsblab monitor: no node of lab {lab.lab!r} answered within {ONCE_LISTEN_S:g} s "
        f"(looked {reach_description(lab, connect)})",
        file=sys.stderr,
    )
    return 1


def _wait_for_a_node(client: MonitorClient, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not client.other_nodes():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def _once(client: MonitorClient, connect: list[str], as_json: bool) -> int:
    time.sleep(ONCE_LISTEN_S)
    if not client.other_nodes():
        return _nobody_answers(client, connect)
    snapshot = client.model.snapshot()
    if as_json:
        print(json.dumps(snapshot.to_dict()), flush=True)
        return 0
    from rich.console import Console

    from nsblab.monitor.render import snapshot_renderable

    console = Console(width=None if sys.stdout.isatty() else PIPE_WIDTH)
    console.print(snapshot_renderable(snapshot))
    return 0


def _json_lines(client: MonitorClient, connect: list[str], duration: float | None) -> int:
    # Nodes leaving later is news the lines report; a lab never heard from is an error.
    if not _wait_for_a_node(client, ONCE_LISTEN_S):
        return _nobody_answers(client, connect)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    deadline = None if duration is None else time.monotonic() + duration
    while not stop.wait(JSON_PERIOD_S):
        print(json.dumps(client.model.snapshot().to_dict()), flush=True)
        if deadline is not None and time.monotonic() >= deadline:
            break
    return 0
