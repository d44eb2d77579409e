"""``nsblab khepera URL COMMAND [ARGS]``: poke one robot by hand.

    nsblab khepera /dev/rfcomm0 version
    nsblab khepera /dev/rfcomm0 speed 0.05 0.05 [--for 2]
    nsblab khepera socket://127.0.0.1:7001 position
    nsblab khepera /dev/rfcomm0 write-byte 7 171      (W,171,7: the byte 171 at address 7)
    nsblab khepera --config lab.yaml --robot 3 - proximity     (- : the robot's configured link)

Speeds are rim speeds in m/s, converted with the robot's units and checked against its wheel
limits (``--config``/``--robot``; the paper robot's otherwise). Like the firmware, a speed holds
after the command returns unless ``--for`` is given; ``stop`` stops. Any failure prints one line
naming the robot and the URL and exits 2.
"""

from __future__ import annotations

import argparse
import time

from nsblab.config import Robot, load_config
from nsblab.driver.client import LED_ACTIONS, DriverError, Khepera
from nsblab.driver.link import DEFAULT_BAUD, LinkError
from nsblab.errors import UserError
from nsblab.khepera.protocol import CommandValueError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "khepera",
        help="send one command to one robot over its serial link",
        description="Send one command to one Khepera II and print its reply.",
    )
    parser.add_argument(
        "url", help="pyserial URL: /dev/rfcomm0, socket://host:port, a pty; '-': the config's"
    )
    parser.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="baud rate (default 115200)")
    parser.add_argument("--timeout", type=float, default=0.3, help="reply timeout, s (default 0.3)")
    parser.add_argument("--retries", type=int, default=3, help="retries per command (default 3)")
    parser.add_argument("--config", help="lab file (or built-in name) for units and limits")
    parser.add_argument("--robot", type=int, help="robot id in --config")
    commands = parser.add_subparsers(dest="khepera_command", metavar="COMMAND", required=True)
    commands.add_parser("version", help="firmware versions (B)")
    speed = commands.add_parser("speed", help="set wheel speeds, m/s at the rim (D)")
    speed.add_argument("left", type=float)
    speed.add_argument("right", type=float)
    speed.add_argument("--for", dest="hold_s", type=float, help="hold this long (s), then stop")
    commands.add_parser("stop", help="stop both wheels (D,0,0)")
    commands.add_parser("read-speed", help="current wheel speeds (E)")
    commands.add_parser("position", help="position counters, pulses (H)")
    setpos = commands.add_parser("set-position", help="set the position counters, pulses (G)")
    setpos.add_argument("left", type=int)
    setpos.add_argument("right", type=int)
    commands.add_parser("proximity", help="8 IR proximity values (N)")
    commands.add_parser("ambient", help="8 ambient-light values (O)")
    led = commands.add_parser("led", help="switch an LED (L)")
    led.add_argument("n", type=int, choices=(0, 1))
    led.add_argument("action", choices=tuple(LED_ACTIONS))
    read_byte = commands.add_parser("read-byte", help="read a byte on the extension bus (R)")
    read_byte.add_argument("address", type=int, help="0..255")
    write_byte = commands.add_parser(
        "write-byte",
        help="write a byte on the extension bus (W; the robot takes W,value,address)",
    )
    write_byte.add_argument("address", type=int, help="0..255")
    write_byte.add_argument("value", type=int, help="0..255")
    raw = commands.add_parser("raw", help="send one raw line, print the reply")
    raw.add_argument("line")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    robot = _robot(args)
    url = robot.link if args.url == "-" else args.url
    name = f"robot {robot.id}" if args.robot is not None else "robot"
    client = Khepera(
        robot, url, name=name, timeout_s=args.timeout, retries=args.retries, baud=args.baud
    )
    try:
        if args.khepera_command == "speed":
            client.speed_units(args.left, args.right)  # refuse before touching the robot
        client.connect()
        try:
            _ACTIONS[args.khepera_command](client, args)
        finally:
            client.close(stop=False)  # a speed set by hand holds, as on the firmware
    except (DriverError, LinkError) as exc:
        raise UserError(str(exc)) from exc
    except CommandValueError as exc:
        raise UserError(f"{name} at {url}: {exc}") from exc
    return 0


def _robot(args: argparse.Namespace) -> Robot:
    """The robot whose units and limits apply: from --config/--robot, else the paper's."""
    if args.robot is not None and args.config is None:
        raise UserError("--robot needs --config")
    lab = load_config(args.config or "paper")
    if args.robot is None:
        if args.url == "-":
            raise UserError("URL '-' (the configured link) needs --config and --robot")
        return lab.robots[0]
    try:
        return lab.robot(args.robot)
    except KeyError as exc:
        raise UserError(f"--robot {args.robot}: {exc.args[0]}") from exc


def _speed(k: Khepera, args: argparse.Namespace) -> None:
    left, right = k.set_speed(args.left, args.right)
    unit = k.robot.speed_unit_m_s
    print(f"speed set: left {left} right {right} units ({left * unit:.3f} {right * unit:.3f} m/s)")
    if args.hold_s is not None:
        time.sleep(max(0.0, args.hold_s))
        k.stop()
        print("stopped")


def _print_values(values: tuple[int, ...]) -> None:
    print(" ".join(map(str, values)))


def _raw(k: Khepera, args: argparse.Namespace) -> None:
    reply = k.raw(args.line)
    if reply is None:
        raise DriverError(k.name, k.url, f"no reply to {args.line!r} in {k.timeout_s} s")
    print(reply.decode("ascii", "backslashreplace").rstrip("\r\n"))


_ACTIONS = {
    "version": lambda k, a: print("bios {} protocol {}".format(*k.version_info)),
    "speed": _speed,
    "stop": lambda k, a: (k.stop(), print("stopped")),
    "read-speed": lambda k, a: print("left {:.3f} right {:.3f} m/s".format(*k.read_speed())),
    "position": lambda k, a: print("left {} right {} pulses".format(*k.read_position())),
    "set-position": lambda k, a: k.set_position(a.left, a.right),
    "proximity": lambda k, a: _print_values(k.proximity()),
    "ambient": lambda k, a: _print_values(k.ambient()),
    "led": lambda k, a: k.led(a.n, a.action),
    "read-byte": lambda k, a: print(k.read_byte(a.address)),
    "write-byte": lambda k, a: k.write_byte(a.address, a.value),
    "raw": _raw,
}
