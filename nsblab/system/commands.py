"""Sub-commands of the live system: ``node``, ``run`` (the daemon) and ``demo``."""

from __future__ import annotations

import argparse

from nsblab.system.runtime import add_bus_arguments, add_node_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    node = subparsers.add_parser("node", help="run one node (vision, controller, driver, emulator)")
    add_node_arguments(node)
    node.set_defaults(func=_node)

    run = subparsers.add_parser("run", help="the lab daemon: start and supervise the nodes")
    run.add_argument("--config", default="paper", help="lab file or built-in name")
    run.add_argument(
        "--nodes", help="node kinds, comma-separated (default vision,controller,driver)"
    )
    run.add_argument("--record", metavar="FILE", help="record the lab's bus to FILE (MCAP)")
    add_bus_arguments(run)
    run.set_defaults(func=_run)

    demo = subparsers.add_parser("demo", help="the escort mission on the built-in emulated lab")
    demo.add_argument("--config", default="paper", help="lab file or built-in name")
    demo.add_argument("--duration", type=float, help="stop after this many seconds")
    demo.add_argument("--out", help="run folder (default runs/demo-<time>)")
    demo.add_argument("--record", metavar="FILE", help="also record the bus to FILE (MCAP)")
    demo.add_argument(
        "--frames",
        choices=["jpeg", "raw"],
        default="jpeg",
        help="how the virtual cameras send frames: their JPEG (default), or raw BGR (their JPEG "
        "decoded in the emulator; 3.7 MB a frame)",
    )
    demo.set_defaults(func=_demo)


def _node(args: argparse.Namespace) -> int:
    from nsblab.system.runtime import run_node

    return run_node(args)


def _run(args: argparse.Namespace) -> int:
    from nsblab.system.daemon import run_daemon

    return run_daemon(args)


def _demo(args: argparse.Namespace) -> int:
    from nsblab.system.demo import run_demo

    return run_demo(args)
