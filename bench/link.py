"""Bench of the Khepera link: round trips of D and H, and a six-robot round of speed commands.

    OMP_NUM_THREADS=1 python bench/link.py [--samples 2000] [--rounds 200]

Runs the in-process emulator (the paper's six robots) over pseudo-terminals and over TCP, first
with no latency model, then with a 20 ms Bluetooth latency model (``emulation.latency.mean_s``),
and prints one table. Round trip = from the driver's write to a reply that parses (the client's
own RTT window). A round = one D to each of the six robots, sent one after the other
(sequential) or all at once by :class:`~nsblab.driver.client.Team` (concurrent).

Goals: sub-millisecond median round trip without latency; a concurrent six-robot round well
inside one 70 ms control period with 20 ms latency.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

from nsblab.config import Lab, load_config
from nsblab.driver.client import Khepera, Team
from nsblab.sim_backend.emulator import Emulator

PERIOD_S = 0.07


def bench_lab(latency_s: float) -> Lab:
    """The paper's lab with the given Bluetooth latency on every robot's link."""
    lab = load_config("paper")
    robots = [
        r.model_copy(
            update={
                "emulation": r.emulation.model_copy(
                    update={"latency": r.emulation.latency.model_copy(update={"mean_s": latency_s})}
                )
            }
        )
        for r in lab.robots
    ]
    return lab.model_copy(update={"robots": robots})


def quantiles_ms(samples: list[float]) -> tuple[float, float]:
    """Median and p99 (nearest rank) in milliseconds."""
    ordered = sorted(samples)
    p99 = ordered[max(0, -(-99 * len(ordered) // 100) - 1)]
    return 1e3 * statistics.median(ordered), 1e3 * p99


def round_trips(client: Khepera, call: Callable[[], object], n: int) -> list[float]:
    """n exchanges, each one's round-trip time from the client's RTT window."""
    times = []
    for _ in range(n):
        call()
        times.append(client.stats().rtt_last_s)
    return times


def timed_rounds(send_round: Callable[[], object], n: int) -> list[float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        send_round()
        times.append(time.perf_counter() - t0)
    return times


def run_case(transport: str, latency_s: float, samples: int, rounds: int) -> list[tuple]:
    """Rows (link, measure, n, median ms, p99 ms) for one transport and latency."""
    lab = bench_lab(latency_s)
    # No symlinks at the config's link paths: a running `nsblab emulate` may own them.
    emulator = Emulator(lab, transport=transport, make_links=False)
    emulator.start()
    team = Team(lab, urls=emulator.urls, timeout_s=max(0.2, 10 * latency_s))
    try:
        team.connect()
        return measure(team, f"{transport}, latency {latency_s * 1e3:.0f} ms", latency_s,
                       samples, rounds)  # fmt: skip
    finally:
        team.close()
        emulator.stop()


def measure(team: Team, label: str, latency_s: float, samples: int, rounds: int) -> list[tuple]:
    clients = list(team.clients.values())
    first = clients[0]
    rows = []
    n = samples if latency_s == 0 else max(50, samples // 40)
    for name, call in (
        ("D round trip", lambda: first.set_speed_units(5, -5)),
        ("H round trip", first.read_position),
    ):
        rows.append((label, name, n, *quantiles_ms(round_trips(first, call, n))))
    speeds = {c.robot.id: (0.04, -0.04) for c in clients}

    def sequential() -> None:
        for c in clients:
            c.set_speed(0.04, -0.04)

    def concurrent() -> None:
        if not all(team.send_round(speeds).values()):
            raise RuntimeError("a robot did not confirm its speed")

    m = rounds if latency_s == 0 else max(20, rounds // 4)
    for name, call in (("6-robot round, sequential", sequential),
                       ("6-robot round, concurrent", concurrent)):  # fmt: skip
        rows.append((label, name, m, *quantiles_ms(timed_rounds(call, m))))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=2000, help="round trips per case")
    parser.add_argument("--rounds", type=int, default=200, help="six-robot rounds per case")
    args = parser.parse_args(argv)
    rows = []
    for latency_s in (0.0, 0.02):
        for transport in ("pty", "tcp"):
            rows += run_case(transport, latency_s, args.samples, args.rounds)
    print(f"{'link':<20} {'measure':<27} {'n':>5} {'median ms':>10} {'p99 ms':>9}")
    for label, name, n, median, p99 in rows:
        print(f"{label:<20} {name:<27} {n:>5} {median:>10.3f} {p99:>9.3f}")
    rtt = [r for r in rows if r[0].endswith(" 0 ms") and "round trip" in r[1]]
    worst_rtt = max(r[3] for r in rtt)
    worst_round = max(r[3] for r in rows if r[0].endswith("20 ms") and "concurrent" in r[1])
    print(f"goal: median round trip < 1 ms without latency: worst {worst_rtt:.3f} ms")
    print(
        f"goal: concurrent 6-robot round well inside {PERIOD_S * 1e3:.0f} ms with 20 ms latency:"
        f" worst median {worst_round:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
