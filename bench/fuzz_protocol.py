"""Coverage-guided fuzzing of the Khepera II codec and the emulated firmware with atheris.

    OMP_NUM_THREADS=1 /work/venv/bin/python bench/fuzz_protocol.py -max_total_time=30

Each input is split by a FuzzedDataProvider into a reply line (parsed as the answer to every
command), a request line and a byte stream cut by the framer and executed by the firmware of the
paper's six-robot World, which is then stepped so C moves and the position loop run too. The
three are raw bytes, protocol tokens, or table requests with edge-case arguments.
Any exception other than the codec's own ``ProtocolError`` is a crash, as is a firmware state
outside its invariants (finite wheel speeds inside the robot's limits, 32-bit counters).
libFuzzer flags (``-runs=N``, ``-max_total_time=S``, a corpus directory) pass straight through.
"""

from __future__ import annotations

import os
import random
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

import atheris
import numpy as np

import nsblab.config  # noqa: F401  (pydantic and the schema stay uninstrumented)

with atheris.instrument_imports(include=["nsblab"]):
    from nsblab.config import load_config
    from nsblab.khepera import protocol as kp
    from nsblab.sim_backend.firmware import TICK_S, Firmware
    from nsblab.sim_backend.world import World

LAB = load_config("paper", overrides={"robot_defaults": {"emulation": {"ir_noise": 3.0}}})
WORLD = World(LAB, seed=1)
FIRMWARE = [Firmware(WORLD, i, random.Random(i)) for i in range(len(LAB.robots))]
TOKENS = [bytes([c]) for c in b"ABCDEFGHIJKLNOPTbhnz0123456789,-\r\n"] + [
    b"2147483647", b"-2147483648", b"127", b"-255", b"1023", b"1" * 70,
]  # fmt: skip
LETTERS = sorted(kp.COMMANDS)
# The world's clamp: the robots' physical limit (the controller's limits are the driver's).
LIMITS = np.array(
    [[-r.wheel_speed_physical_max_m_s, r.wheel_speed_physical_max_m_s] for r in LAB.robots]
)


def check_replies(line: bytes) -> None:
    for cmd, spec in kp.COMMANDS.items():
        try:
            if spec.values is None:
                kp.parse_version_reply(line)
            else:
                kp.parse_reply(cmd, line)
        except kp.ReplyError:
            pass
    kp.is_reboot_banner(line)


def check_request(line: bytes) -> None:
    try:
        request = kp.parse_request(line)
    except kp.RequestError as exc:
        if exc.reply not in (kp.COMMAND_NOT_FOUND, kp.PROTOCOL_ERROR):
            raise AssertionError(f"unknown error reply {exc.reply!r}") from exc
        return
    if kp.parse_request(request.encode()) != request:
        raise AssertionError(f"{line!r} does not round-trip")


def run_firmware(stream: bytes, robot: int, steps: int) -> None:
    framer = kp.RequestFramer()
    firmware = FIRMWARE[robot]
    for line in framer.feed(stream):
        firmware.handle(line, WORLD.t)
    for _ in range(steps):
        WORLD.step(TICK_S)
        for fw in FIRMWARE:
            fw.tick(WORLD.t)
    speeds = WORLD.wheel_speeds
    if not np.all(np.isfinite(speeds)):
        raise AssertionError(f"non-finite wheel speeds {speeds}")
    if np.any(speeds < LIMITS[:, :1] - 1e-12) or np.any(speeds > LIMITS[:, 1:] + 1e-12):
        raise AssertionError(f"wheel speeds {speeds} outside the limits")
    for i in range(len(FIRMWARE)):
        if not all(kp.INT32_MIN <= c <= kp.INT32_MAX for c in WORLD.encoders(i)):
            raise AssertionError(f"counters {WORLD.encoders(i)} overflow 32 bits")


def protocol_like(fdp: atheris.FuzzedDataProvider) -> bytes:
    """A stream of protocol tokens, so that valid commands (and near misses) come up often."""
    n = fdp.ConsumeIntInRange(0, 60)
    return b"".join(TOKENS[fdp.ConsumeIntInRange(0, len(TOKENS) - 1)] for _ in range(n))


def structured(fdp: atheris.FuzzedDataProvider) -> bytes:
    """A few requests of the table with about the right argument count and edge-case values."""
    lines = []
    for _ in range(fdp.ConsumeIntInRange(1, 6)):
        spec = kp.COMMANDS[LETTERS[fdp.ConsumeIntInRange(0, len(LETTERS) - 1)]]
        count = max(spec.n_args + fdp.ConsumeIntInRange(-1, 1), 0)
        args = [str(fdp.ConsumeIntInRange(-(2**32), 2**32)) if fdp.ConsumeBool()
                else str(fdp.ConsumeIntInRange(-300, 300)) for _ in range(count)]  # fmt: skip
        end = (b"\r", b"\n", b"\r\n")[fdp.ConsumeIntInRange(0, 2)]
        lines.append(",".join([spec.letter, *args]).encode() + end)
    return b"".join(lines)


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    kind = fdp.ConsumeIntInRange(0, 2)
    raw = lambda f: f.ConsumeBytes(f.ConsumeIntInRange(0, 80))  # noqa: E731
    take = (raw, protocol_like, structured)[kind]
    check_replies(take(fdp))
    check_request(take(fdp))
    robot = fdp.ConsumeIntInRange(0, len(FIRMWARE) - 1)
    steps = fdp.ConsumeIntInRange(0, 5)
    run_firmware(take(fdp), robot, steps)


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
