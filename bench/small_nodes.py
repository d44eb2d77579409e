"""CPU of the emulator's robots and the driver under a fixed load, whatever else the machine runs.

In a demo the drivers' and the emulator's work follows the pose sets, so on a starved machine
they look cheaper than they are. Here one process holds the emulator (six robots on ptys, the
paper lab's link model), a driver node and a stand-in controller that sends every robot a wheel
command each period, ``apply_at`` one delay L ahead, over a real Zenoh session on loopback. After
a warm-up it prints the cores (CPU seconds per wall second, from ``/proc/self/task``) of each
group of threads: the drivers' robot workers, the emulated robots and tick, the bus (Zenoh's
threads and its callbacks), the stand-in controller; against the issue #19 goal of ≤ 0.05 core
for each of the driver and the emulator.

    OMP_NUM_THREADS=1 python bench/small_nodes.py --duration 20
"""

from __future__ import annotations

import argparse
import os
import threading
import time

from nsblab.bus import Bus
from nsblab.bus.cpu import NODE_GOAL_CORES
from nsblab.bus.messages import WheelCommand
from nsblab.config import load_config
from nsblab.config.schema import Lab
from nsblab.driver.node import DriverNode
from nsblab.sim_backend.emulator import Emulator

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
SPEED_M_S = 0.03  # back and forth, so the robots stay near their start
LEG_PERIODS = 30


def thread_cpu() -> dict[int, float]:
    """CPU seconds of every thread of this process, by native id."""
    cpu = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended in between
        cpu[int(tid)] = (int(fields[11]) + int(fields[12])) * TICK_S
    return cpu


def group_of(name: str | None) -> str:
    """The part a thread counts in, by the name its code gives it."""
    if name is None or "pyo3" in name:
        return "bus (Zenoh threads, callbacks)"
    if name.startswith("emulated-robot") or name == "emulator-tick":
        return "emulator (robots, tick)"
    if name.startswith(("robot-", "khepera-")):
        return "driver (robot workers)"
    return name


def command_loop(lab: Lab, bus: Bus, stop: threading.Event) -> None:
    """Every robot a command each period, due one delay L later, as the controller sends them."""
    publishers = {r.id: bus.publisher(bus.keys.cmd(r.id), WheelCommand) for r in lab.robots}
    delay = lab.controller.actuation_delay_s
    seq, due = 0, time.monotonic()
    while not stop.is_set():
        seq += 1
        now = time.time()
        speed = SPEED_M_S if (seq // LEG_PERIODS) % 2 else -SPEED_M_S
        for robot, publisher in publishers.items():
            command = WheelCommand(
                robot=robot,
                seq=seq,
                stamp=now,
                capture_stamp=now,
                left=speed,
                right=speed,
                apply_at=now + delay,
            )
            publisher.put(command)
        due += lab.period_s
        stop.wait(max(0.0, due - time.monotonic()))


def measure(duration_s: float, warmup_s: float) -> None:
    lab = load_config("paper").model_copy(update={"lab": f"small-nodes-{os.getpid()}"})
    endpoint = f"tcp/127.0.0.1:{17000 + os.getpid() % 1000}"
    emulator = Emulator(lab, transport="pty", make_links=False).start()
    driver_bus = Bus(lab, "driver", listen=[endpoint])
    controller_bus = Bus(lab, "controller", connect=[endpoint])
    driver = DriverNode(lab, driver_bus, urls=emulator.urls)
    stop = threading.Event()
    sender = threading.Thread(
        target=command_loop, args=(lab, controller_bus, stop), name="stand-in controller"
    )
    try:
        driver.start()
        sender.start()
        time.sleep(warmup_s)
        written0 = sum(w.written for w in driver.workers.values())
        first = thread_cpu()
        time.sleep(duration_s)
        last = thread_cpu()
        names = {t.native_id: t.name for t in threading.enumerate()}  # before they end
        written = sum(w.written for w in driver.workers.values()) - written0
        late = sum(w.late for w in driver.workers.values())
    finally:
        stop.set()
        sender.join(2.0)
        driver.stop()
        emulator.stop()
        controller_bus.close()
        driver_bus.close()
    cores: dict[str, float] = {}
    for tid, cpu in last.items():
        part = group_of(names.get(tid))
        cores[part] = cores.get(part, 0.0) + (cpu - first.get(tid, 0.0)) / duration_s
    expected = duration_s / lab.period_s * len(lab.robots)
    print(f"\n== {len(lab.robots)} robots, {duration_s:.0f} s, T {lab.period_s * 1e3:.0f} ms ==")
    print(f"  commands written {written} of {expected:.0f} sent; late {late} in all")
    for part, value in sorted(cores.items(), key=lambda item: -item[1]):
        goal = f"   (goal ≤ {NODE_GOAL_CORES:g})" if part.startswith(("driver", "emulator")) else ""
        print(f"  CPU {part:<36} {value:6.3f} core{goal}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="measured seconds")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring")
    args = parser.parse_args()
    measure(args.duration, args.warmup)


if __name__ == "__main__":
    main()
