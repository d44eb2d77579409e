"""CPU of one small message on the bus: its put, and its whole trip between two sessions.

The small nodes' own Python work per message (build, validate, encode, decode: ~10–60 µs) is a
fraction of what Zenoh spends carrying it (the caller's put, the sender's TX and the receiver's
RX and callback threads). This puts a driver's RobotState ``--count`` times, one each
``--gap`` s, from one session to a subscriber in another over TCP on loopback, and prints the
CPU (``/proc/self/task``: both sessions, every thread) per message, the part of it spent in the
caller's ``put``, and the cost of the pacing loop alone, to subtract.

    OMP_NUM_THREADS=1 python bench/bus_message_cost.py --count 2000
"""

from __future__ import annotations

import argparse
import os
import time

from nsblab.bus import Bus
from nsblab.bus.messages import LastCommand, Odometry, RobotState
from nsblab.config import load_config

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def process_cpu_s() -> float:
    """CPU seconds of every thread of this process (the Zenoh runtimes included)."""
    total = 0
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended in between
        total += int(fields[11]) + int(fields[12])
    return total * TICK_S


def a_state() -> RobotState:
    """A robot state as a driver sends it while driving (~400 bytes)."""
    now = time.time()
    command = LastCommand(
        seq=1, left=0.1, right=0.1, stamp=now, apply_at=now, sent=now, received=now, acked_s=0.004
    )
    return RobotState(
        robot=1,
        stamp=now,
        link="up",
        rtt_s=0.004,
        odometry=Odometry(left=1000, right=2000),
        ir=[100] * 8,
        last_command=command,
        written=100,
    )


def measure(count: int, gap_s: float) -> None:
    lab = load_config("paper").model_copy(update={"lab": f"bus-cost-{os.getpid()}"})
    endpoint = f"tcp/127.0.0.1:{18000 + os.getpid() % 1000}"
    received = [0]
    with (
        Bus(lab, "sender", listen=[endpoint]) as sender,
        Bus(lab, "receiver", connect=[endpoint]) as receiver,
    ):
        receiver.subscribe(receiver.keys.state_all, RobotState, lambda m, k: _count(received))
        publisher = sender.publisher(sender.keys.state(1), RobotState)
        if not publisher.wait_matching(5.0):
            raise SystemExit("the subscriber never matched")
        time.sleep(0.5)  # links settled
        state = a_state()
        in_put, cpu0 = 0.0, process_cpu_s()
        for _ in range(count):
            t0 = time.thread_time()
            publisher.put(state)
            in_put += time.thread_time() - t0
            time.sleep(gap_s)
        time.sleep(0.3)  # the last ones delivered
        trip = process_cpu_s() - cpu0
        cpu0 = process_cpu_s()
        for _ in range(count):
            time.sleep(gap_s)
        pacing = process_cpu_s() - cpu0
    print(f"\n== {count} RobotState puts, one each {gap_s * 1e3:g} ms; {received[0]} received ==")
    print(f"  CPU per message, both sessions  {(trip - pacing) / count * 1e6:7.0f} µs")
    print(f"  … of which in the caller's put  {in_put / count * 1e6:7.0f} µs")
    print(f"  (pacing loop alone, subtracted  {pacing / count * 1e6:7.0f} µs)")


def _count(received: list[int]) -> None:
    received[0] += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=2000, help="messages put")
    parser.add_argument("--gap", type=float, default=0.002, help="seconds between puts")
    args = parser.parse_args()
    measure(args.count, args.gap)


if __name__ == "__main__":
    main()
