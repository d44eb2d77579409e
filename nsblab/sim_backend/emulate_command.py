"""``nsblab emulate``: serve an emulated Khepera II team until SIGINT/SIGTERM.

    nsblab emulate [--config FILE] [--robots N] [--tcp PORT]

Prints ``robot <id> <url>`` per robot, then ``ready``; a driver opens each URL with
``serial.serial_for_url``. On exit every robot is stopped and the pty symlinks are removed.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from nsblab.config.loader import load_config, validate_config
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.sim_backend.emulator import Emulator
from nsblab.sim_backend.endpoints import is_link_path
from nsblab.sim_backend.world import overlapping_robots, start_poses

# Where the links of an emulated lab live when the lab file names none to follow: not /tmp/nsblab,
# which Python started in /tmp would import as an empty namespace package named nsblab.
LINKS_DIR = Path("/tmp/nsblab-links")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "emulate",
        help="emulate a Khepera II team on pseudo-terminals or TCP ports",
        description="Serve one emulated Khepera II per robot of the lab, all in one World.",
    )
    parser.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    parser.add_argument(
        "--robots", type=int, metavar="N",
        help="the first N robots of the config, or more made from its robot defaults",
    )  # fmt: skip
    parser.add_argument(
        "--tcp", type=int, metavar="PORT",
        help="serve robot k on 127.0.0.1:PORT+k instead of a pseudo-terminal (0: free ports)",
    )  # fmt: skip
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    lab = load_config(args.config)
    if args.robots is not None:
        lab = resize_team(lab, args.robots)
    if args.tcp is not None and not 0 <= args.tcp <= 65535 - len(lab.robots):
        raise UserError(f"--tcp {args.tcp}: ports {args.tcp}..+{len(lab.robots) - 1} are invalid")
    transport = "tcp" if args.tcp is not None else "pty"
    done = threading.Event()
    previous = {s: signal.signal(s, lambda *_: done.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    emulator = Emulator(lab, transport=transport, base_port=args.tcp)
    try:
        emulator.start()
        for robot_id, url in emulator.urls.items():
            print(f"robot {robot_id} {url}")
        print("ready", flush=True)
        done.wait()
    finally:
        emulator.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("stopped", file=sys.stderr)
    return 0


def resize_team(lab: Lab, n: int) -> Lab:
    """The lab with its first n robots, or extended with robots made from ``robot_defaults``.

    New robots take the next free ids and marker ids, a link beside the last configured one
    (``robot-<id>``) and the World's default start row; overlapping starts are an error.
    """
    if n < 1:
        raise UserError(f"--robots {n}: need at least one robot")
    robots = [r.model_dump() for r in lab.robots[:n]]
    next_id = max(r.id for r in lab.robots) + 1
    next_marker = max(r.marker_id for r in lab.robots) + 1
    last_link = lab.robots[-1].link
    folder = Path(last_link).parent if is_link_path(last_link) else LINKS_DIR / lab.lab
    while len(robots) < n:
        robots.append(
            {**lab.robot_defaults, "id": next_id, "marker_id": next_marker,
             "link": str(folder / f"robot-{next_id}")}
        )  # fmt: skip
        next_id, next_marker = next_id + 1, next_marker + 1
    data = {**lab.model_dump(), "robots": robots}
    resized = validate_config(data, source=f"{lab.lab} with --robots {n}")
    clash = overlapping_robots(resized, start_poses(resized))
    if clash is not None:
        raise UserError(f"--robots {n}: robots {clash[0]} and {clash[1]} start overlapping")
    return resized
