"""``nsblab router`` and ``nsblab estop``."""

from __future__ import annotations

import argparse
import os
import sys

from nsblab.bus.address import command_overrides
from nsblab.bus.estop import send_estop
from nsblab.bus.messages import EStop
from nsblab.bus.router import run_router
from nsblab.bus.session import Bus
from nsblab.config import load_config


def register(subparsers: argparse._SubParsersAction) -> None:
    router = subparsers.add_parser(
        "router",
        help="run a Zenoh router joining the lab's machines (until SIGINT/SIGTERM)",
        description="Run a Zenoh router for the lab: nodes on other machines connect to it in "
        "client mode. Authentication, TLS and access control come from the lab file's zenoh "
        "section. Prints each listen endpoint, then 'ready'.",
    )
    router.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    _endpoint_options(
        router, listen_help="listen endpoint (default: zenoh.listen or tcp/[::]:7447)"
    )
    router.set_defaults(func=_router)

    estop = subparsers.add_parser(
        "estop",
        help="stop every robot of the lab (latched until --reset)",
        description="Publish an engaged e-stop on control/estop (sent several times); every "
        "driver stops its robots and keeps them stopped until 'nsblab estop --reset'. Reaches "
        "the lab that 'nsblab run' or 'nsblab demo' runs on this machine with the same --config, "
        "else the lab file's endpoints; exit 1 if no subscriber was reachable.",
    )
    estop.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    estop.add_argument("--reset", action="store_true", help="release the latched e-stop")
    estop.add_argument("--by", default=f"operator@{os.uname().nodename}", help="who (logged)")
    estop.add_argument("--reason", default="", help="why (logged)")
    _endpoint_options(estop, listen_help="extra listen endpoint of this session")
    estop.set_defaults(func=_estop)


def _endpoint_options(parser: argparse.ArgumentParser, listen_help: str) -> None:
    parser.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help=listen_help
    )
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )


def _router(args: argparse.Namespace) -> int:
    return run_router(load_config(args.config), listen=args.listen, connect=args.connect)


def _estop(args: argparse.Namespace) -> int:
    lab = load_config(args.config)
    engaged = not args.reset
    node = f"estop-{os.getpid()}"
    overrides = command_overrides(lab, args.connect, args.listen)
    with Bus(lab, node, announce=False, **overrides) as bus:
        publisher = bus.publisher(bus.keys.estop, EStop)
        matched = send_estop(publisher, engaged, args.by, args.reason)
    what = "engaged" if engaged else "reset"
    if not matched:
        print(
            f"nsblab estop: {what}, but no subscriber of {bus.keys.estop} was reachable "
            f"(is lab {lab.lab!r} running, its drivers connected?)",
            file=sys.stderr,
        )
        return 1
    print(f"e-stop {what} on {bus.keys.estop}")
    return 0
