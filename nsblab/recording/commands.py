"""``nsblab record`` and ``nsblab replay`` (heavy imports inside the commands)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    record = subparsers.add_parser(
        "record",
        help="record every message of the lab into an MCAP file (until Ctrl-C)",
        description="Write every message on nsblab/{lab}/** to an MCAP file (one channel per key, "
        "JSON schemas; opens in Foxglove and the mcap tools). Invalid payloads are counted, not "
        "written. SIGINT/SIGTERM or --duration ends it and finishes the file. Reaches the lab "
        "that 'nsblab run' or 'nsblab demo' runs on this machine with the same --config, else "
        "the lab file's endpoints.",
    )
    record.add_argument("--config", default="paper", help="lab file or built-in name")
    record.add_argument("--out", required=True, type=Path, help="the MCAP file to write")
    record.add_argument(
        "--frames", action="store_true", help="also record camera frames (foxglove images)"
    )
    record.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    _endpoints(record)
    record.set_defaults(func=_record)

    replay = subparsers.add_parser(
        "replay",
        help="republish a recording on Zenoh at its original timing",
        description="Republish a recording's messages on their keys at the recorded timing "
        "(or --speed times faster), their stamps shifted to now unless --keep-stamps. Robot "
        "commands (robot/*/cmd) and e-stops (control/estop) are NOT republished unless "
        "--include-commands: old commands would move a live lab's robots, an old e-stop reset "
        "would release its e-stop. Reaches the lab that 'nsblab run' or 'nsblab demo' runs on "
        "this machine under the same name, else the lab file's endpoints.",
    )
    replay.add_argument("recording", type=Path, help="the MCAP file")
    replay.add_argument(
        "--config",
        help="lab file or built-in name (default: the lab in the recording); its "
        "lab name replaces the recorded one in the keys",
    )
    replay.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    replay.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    replay.add_argument(
        "--topics",
        nargs="+",
        metavar="KEYEXPR",
        help="only these key expressions (Zenoh wildcards; relative ones are under nsblab/{lab}/)",
    )
    replay.add_argument(
        "--include-commands",
        action="store_true",
        help="also republish robot/*/cmd and control/estop (moves live robots!)",
    )
    replay.add_argument(
        "--keep-stamps",
        action="store_true",
        help="send the recorded bytes as they were (default: stamps shifted to now, scaled by "
        "--speed, so the replay looks live)",
    )
    replay.add_argument(
        "--wait",
        type=float,
        default=2.0,
        metavar="S",
        help="wait up to S s for a subscriber before starting (default 2)",
    )
    _endpoints(replay)
    replay.set_defaults(func=_replay)


def _endpoints(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to"
    )
    parser.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on"
    )


def _record(args: argparse.Namespace) -> int:
    from nsblab.bus.address import command_overrides
    from nsblab.config import load_config
    from nsblab.errors import UserError
    from nsblab.recording.record import record_command

    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration must be > 0 s, got {args.duration}")
    lab = load_config(args.config)
    overrides = command_overrides(lab, args.connect, args.listen)
    return record_command(lab, args.out, args.frames, args.duration, overrides)


def _replay(args: argparse.Namespace) -> int:
    from nsblab.recording.replay import replay_command

    return replay_command(args)
