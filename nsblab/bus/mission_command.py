"""``nsblab mission``: start, pause, resume, stop, advance or read the mission; move its target.

Each action is one query on ``controller/mission`` (a :class:`MissionCommand`, answered with a
:class:`MissionState`); ``target X Y`` is the ``move_target`` action, refused here already when
(X, Y) lies outside the arena [0, width_m] × [0, height_m] (m). Exit codes: 0 accepted (or the
state read), 1 refused by the controller or no controller answered, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import TYPE_CHECKING

from nsblab.errors import UserError

if TYPE_CHECKING:
    from nsblab.bus.messages import MissionState

TIMEOUT_S = 5.0

# action → (what --help says, the past tense printed once the controller accepted it)
ACTIONS: dict[str, tuple[str, str]] = {
    "start": ("start the mission: its first phase (the escort: entrap the target)", "started"),
    "pause": ("hold every robot still; the mission keeps its phase", "paused"),
    "resume": ("carry on after a pause", "resumed"),
    "stop": ("end the mission and hold every robot still", "stopped"),
    "state": ("print the mission state as one JSON line", ""),
    "next": ("end the current phase (one whose until has 'operator')", "advanced"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    mission = subparsers.add_parser(
        "mission",
        help="start, pause, resume, stop, advance or read the mission; move its target",
        description="Ask the lab's controller to start, pause, resume or stop the mission, to "
        "end its current phase (next, for a phase that ends on the operator), to take the target "
        "to a new goal, or for the mission state (its phase and what ends it). Reaches the lab "
        "that 'nsblab run' or 'nsblab demo' runs on this machine with the same --config, else "
        "the lab file's endpoints. Exit 0 when the controller accepted (or for state), 1 when it "
        "refused (its reason is printed) or did not answer, 2 for bad input.",
    )
    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: given after the action it overrides, else the value before the action stands.
    common.add_argument(
        "--config", default=argparse.SUPPRESS, help="lab file or built-in name (paper)"
    )
    common.add_argument(
        "--connect",
        action="append",
        default=argparse.SUPPRESS,
        metavar="ENDPOINT",
        help="endpoint to connect to",
    )
    common.add_argument(
        "--timeout",
        type=float,
        default=argparse.SUPPRESS,
        metavar="S",
        help=f"wait up to S s for the controller's answer (default {TIMEOUT_S:g})",
    )
    mission.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    mission.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )
    mission.add_argument(
        "--timeout",
        type=float,
        default=TIMEOUT_S,
        metavar="S",
        help=f"wait up to S s for the controller's answer (default {TIMEOUT_S:g})",
    )
    actions = mission.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, (help_text, _done) in ACTIONS.items():
        actions.add_parser(name, help=help_text, description=help_text + ".", parents=[common])
    target = actions.add_parser(
        "target",
        help="take the target to (X, Y) m on the floor (inside the arena)",
        description="Take the target to the floor point (X, Y) in metres, in the arena's frame "
        "(origin at a corner, 0 <= X <= arena.width_m, 0 <= Y <= arena.height_m); a point "
        "outside the arena is refused before anything is sent.",
        parents=[common],
    )
    target.add_argument("x", type=float, metavar="X", help="goal x (m)")
    target.add_argument("y", type=float, metavar="Y", help="goal y (m)")
    mission.set_defaults(func=_mission)


def check_in_arena(lab_name: str, width_m: float, height_m: float, x: float, y: float) -> None:
    """UserError unless (x, y) lies in [0, width_m] × [0, height_m]."""
    if not (0.0 <= x <= width_m and 0.0 <= y <= height_m and math.isfinite(x + y)):
        raise UserError(
            f"target ({x:g}, {y:g}) m is outside the arena of lab {lab_name!r}: "
            f"0 <= X <= {width_m:g} m, 0 <= Y <= {height_m:g} m (arena.width_m, arena.height_m)"
        )


def _mission(args: argparse.Namespace) -> int:
    from nsblab.bus.address import reach_description, reach_overrides
    from nsblab.bus.connection import BusError
    from nsblab.bus.messages import MessageError, MissionCommand, MissionState, Point2
    from nsblab.bus.session import Bus
    from nsblab.config import load_config

    if not args.timeout > 0:
        raise UserError(f"--timeout must be > 0 s, got {args.timeout}")
    lab = load_config(args.config)
    fields = {}
    if args.action == "target":
        check_in_arena(lab.lab, lab.arena.width_m, lab.arena.height_m, args.x, args.y)
        fields["target"] = Point2(x=args.x, y=args.y)
    action = "move_target" if args.action == "target" else args.action
    command = MissionCommand(
        action=action, by=f"operator@{os.uname().nodename}", stamp=time.time(), **fields
    )
    overrides = reach_overrides(lab, args.connect)
    with Bus(lab, f"mission-{os.getpid()}", announce=False, **overrides) as bus:
        key = bus.keys.mission
        try:
            if not bus.wait_queryable(key, args.timeout):
                raise BusError(f"{key}: no controller within {args.timeout:g} s")
            reply = bus.request(key, command, MissionState, timeout_s=args.timeout)
        except (BusError, MessageError) as exc:
            where = reach_description(lab, args.connect)
            print(
                f"nsblab mission: no answer from the controller of lab {lab.lab!r} "
                f"(looked {where}): {exc}",
                file=sys.stderr,
            )
            return 1
    return _report(args, reply)


def _report(args: argparse.Namespace, reply: MissionState) -> int:
    if args.action == "state":
        print(reply.encode().decode())
        return 0
    if not reply.accepted:
        print(f"nsblab mission: {args.action} refused: {reply.detail}", file=sys.stderr)
        return 1
    if args.action == "target":
        print(f"mission target moved to ({args.x:g}, {args.y:g}) m: {reply.state}")
    else:
        print(f"mission {ACTIONS[args.action][1]}: {reply.state}")
    return 0
