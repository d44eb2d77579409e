"""What a hostile pose set costs: a 2 MB pose set of 60 000 duplicate ids (and 100 000).

    .venv/bin/python bench/messages.py [--reps N]

Prints, per flood size: the time ``decode`` takes to parse and reject it (the duplicate-id
check is linear; before it was quadratic: 4.6 s for 60 000, 9.6 s for 100 000); and, on a real
Zenoh bus to an in-process controller node, the time from the put until the node's stats count
it dropped (by its length, undecoded) and until the node answers the next valid pose set.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import contextlib
import json
import socket
import statistics
import time
import uuid

import zenoh

from nsblab.bus import Bus, MessageError, PoseSet, RobotPose, TargetEstimate, WheelCommand
from nsblab.bus.messages import decode
from nsblab.config import load_config
from nsblab.controller.node import ControllerNode


def flood(entries: int) -> bytes:
    robots = [{"id": 1, "x": 0.1, "y": 0.1, "theta": 0.0}] * entries
    data = {"v": 1, "kind": "pose_set", "seq": 1, "stamp": time.time(), "robots": robots}
    return json.dumps(data).encode()


def decode_s(payload: bytes, reps: int) -> float:
    times = []
    for _ in range(reps):
        started = time.perf_counter()
        with contextlib.suppress(MessageError):
            decode(payload, PoseSet)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def wait(condition, timeout: float = 10.0) -> float:
    started = time.perf_counter()
    while not condition():
        if time.perf_counter() - started > timeout:
            raise TimeoutError("no answer within 10 s")
        time.sleep(0.0005)
    return time.perf_counter() - started


def bus_rejection(payloads: dict[int, bytes]) -> dict[int, tuple[float, float]]:
    """Per flood: (put → counted dropped, then put → next valid set answered), s."""
    lab = load_config("paper", overrides={"lab": f"b{uuid.uuid4().hex[:8]}", "zenoh": {}})
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        rendezvous = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    feeder = Bus(lab, "vision", listen=[rendezvous])
    controller = Bus(lab, "controller", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
    try:
        ControllerNode(lab, controller).start()
        answered: set[int] = set()
        feeder.subscribe(feeder.keys.cmd(1), WheelCommand, lambda c, k: answered.add(c.seq))
        poses = feeder.publisher(feeder.keys.poses, PoseSet)
        poses.wait_matching(5.0)
        robots = [RobotPose(id=r.id, x=0.5, y=0.5, theta=0.0) for r in lab.robots]
        out = {}
        for seq, (entries, payload) in enumerate(payloads.items(), start=1):
            before = controller.stats.dropped["pose_set"]
            started = time.perf_counter()
            feeder.session.put(
                feeder.keys.poses, payload, congestion_control=zenoh.CongestionControl.BLOCK
            )
            dropped = wait(lambda b=before: controller.stats.dropped["pose_set"] > b)
            valid = PoseSet(
                seq=seq, stamp=time.time(), robots=robots, target=TargetEstimate(x=0.8, y=0.7)
            )
            poses.put(valid)
            wait(lambda s=seq: s in answered)
            out[entries] = (dropped, time.perf_counter() - started)
        return out
    finally:
        controller.close()
        feeder.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3, help="decode repetitions (median)")
    args = parser.parse_args()
    payloads = {n: flood(n) for n in (60_000, 100_000)}
    on_bus = bus_rejection(payloads)
    for entries, payload in payloads.items():
        dropped, answered = on_bus[entries]
        print(
            f"{entries:>7} duplicate ids, {len(payload) / 1e6:.1f} MB: decode rejects in "
            f"{1e3 * decode_s(payload, args.reps):.0f} ms; controller node counts it dropped "
            f"{1e3 * dropped:.1f} ms after the put, answers the next pose set "
            f"{1e3 * answered:.1f} ms after it"
        )


if __name__ == "__main__":
    main()
