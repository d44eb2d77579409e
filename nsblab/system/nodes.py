"""The node registry: every kind of lab process, how it is built, and the order they stop in.

``nsblab node KIND``, the daemon (``nsblab run``) and the emulated lab (``nsblab demo``, the
tests) all read this table, so a node kind is added in one place. Each builder imports its
package lazily: the command line lists the kinds without importing OpenCV or Zenoh.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from nsblab.bus.session import Bus
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.lifecycle import Node

Builder = Callable[[Lab, Bus, argparse.Namespace, Path], Node]


@dataclass(frozen=True)
class NodeKind:
    """One kind of node: its name, when it stops (lower first), how it is built and the OS
    priority it asks for (SCHED_FIFO level, nice), see docs/deployment.md."""

    name: str
    stop_order: int  # drivers own the robots: they stop before anything that feeds them
    build: Builder
    priority: tuple[int | None, int | None] = (None, None)


def parse_robot_ids(text: str | None, lab: Lab) -> list[int] | None:
    """``--robots 1,3`` → [1, 3]; UserError naming an id that is not a number or not the lab's."""
    if not text:
        return None
    ids = []
    for part in (p.strip() for p in text.split(",")):
        if not part.isdigit():
            raise UserError(f"--robots: {part!r} is not a robot id (comma-separated integers)")
        ids.append(int(part))
    known = [r.id for r in lab.robots]
    unknown = [i for i in ids if i not in known]
    if unknown:
        raise UserError(f"--robots: no robot {unknown} in lab {lab.lab!r} (robots: {known})")
    return ids


def _vision(lab: Lab, bus: Bus, args: argparse.Namespace, config_dir: Path) -> Node:
    from nsblab.system.virtual import cached_calibration
    from nsblab.vision.node import VisionNode

    # Virtual cameras are calibrated from their rendered reference images: the system wires the
    # emulator's renderer into the vision node, which never imports it.
    return VisionNode(lab, bus, config_dir, fit_virtual=cached_calibration)


def _controller(lab: Lab, bus: Bus, args: argparse.Namespace, config_dir: Path) -> Node:
    from nsblab.controller.node import ControllerNode

    return ControllerNode(lab, bus, autostart=args.autostart, mission_state=args.mission_state)


def _driver(lab: Lab, bus: Bus, args: argparse.Namespace, config_dir: Path) -> Node:
    from nsblab.driver.node import DriverNode

    return DriverNode(lab, bus, parse_robot_ids(args.robots, lab))


def _emulator(lab: Lab, bus: Bus, args: argparse.Namespace, config_dir: Path) -> Node:
    from nsblab.sim_backend.node import EmulatorNode

    return EmulatorNode(
        lab,
        bus,
        transport="tcp" if args.tcp else "pty",
        base_port=args.tcp,
        seed=args.seed,
        frame_encoding=args.frames,
    )


NODES: dict[str, NodeKind] = {
    kind.name: kind
    for kind in (
        # The driver holds each command to its instant: the whole process real-time, so the
        # thread holding the GIL is never pre-empted by ordinary load; it needs a few % CPU.
        # The emulator stands in for cameras that have their own hardware: above the others,
        # so that on a busy PC its capture grid holds as a real camera's would.
        NodeKind("vision", 2, _vision, priority=(None, -5)),
        NodeKind("controller", 1, _controller, priority=(None, -5)),
        NodeKind("driver", 0, _driver, priority=(10, None)),
        NodeKind("emulator", 3, _emulator, priority=(None, -10)),
    )
}
NODE_KINDS: tuple[str, ...] = tuple(NODES)
DAEMON_NODES = ("vision", "controller", "driver")  # a real lab: its robots and cameras are real
EMULATED_LAB_NODES = ("emulator", "vision", "controller", "driver")


def stop_order(kind: str) -> int:
    """When a node of ``kind`` stops (lower first); anything unknown stops last."""
    known = NODES.get(kind)
    return known.stop_order if known is not None else len(NODES)


def parse_kinds(text: str | None, default: Sequence[str]) -> list[str]:
    """``--nodes vision,driver`` → the kinds; UserError naming an unknown one."""
    kinds = [k.strip() for k in text.split(",")] if text else list(default)
    unknown = [k for k in kinds if k not in NODES]
    if unknown or not kinds:
        raise UserError(f"--nodes: unknown node kind(s) {unknown}; known: {', '.join(NODES)}")
    return kinds


def node_priority(kind: str) -> tuple[int | None, int | None]:
    """(SCHED_FIFO level, nice) a node of ``kind`` asks for."""
    return NODES[kind].priority


def build_node(kind: str, lab: Lab, bus: Bus, args: argparse.Namespace, config_dir: Path) -> Node:
    return NODES[kind].build(lab, bus, args, config_dir)
