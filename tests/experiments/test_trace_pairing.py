"""``TraceBuilder`` pairs each control cycle with the truth stamped last before it once that is
final, so the rows do not depend on how two streams interleave on the way (a live run and its
recording hear truth and telemetry in different orders)."""

from __future__ import annotations

import random

import numpy as np
import pytest

from nsblab.bus.messages import SimTruth, Telemetry
from nsblab.config import Lab, load_config
from nsblab.controller.controller import Controller
from nsblab.experiments.trace import TraceBuilder

TRUTH_STEP_S = 0.02
PERIOD_S = 0.07


@pytest.fixture(scope="module")
def lab() -> Lab:
    return load_config("paper")


def truth(lab: Lab, stamp: float) -> SimTruth:
    n = len(lab.robots)
    x = 0.1 + stamp  # every truth its own poses: a wrong pairing shows
    return SimTruth(
        stamp=stamp,
        t=stamp,
        robots=[r.id for r in lab.robots],
        poses=[(x, 0.2 + 0.1 * i, 0.0) for i in range(n)],
        wheel_speeds=[(0.1, 0.1)] * n,
        p_speeds=[0.1] * n,
        target=(x, 0.5),
    )


def telemetry(lab: Lab, seq: int, stamp: float) -> Telemetry:
    n, tasks = len(lab.robots), Controller(lab).task_names
    return Telemetry(
        seq=seq,
        stamp=stamp,
        cycle_s=0.004,
        tasks=tasks,
        task_errors=[0.1] * len(tasks),
        alpha=[1.0] * len(tasks),
        robots=[r.id for r in lab.robots],
        velocity_norms=[[0.05] * n for _ in tasks],
        mission="entrapping",
        task_velocities=[[(0.01, 0.0)] * n for _ in tasks],
        p_velocity=[(0.01, 0.0)] * n,
        wheel_speeds=[(0.05, 0.05)] * n,
    )


def stream(lab: Lab, seconds: float = 2.0) -> list:
    """Truths every 20 ms, cycles every 70 ms (5 ms after a capture), in stamp order."""
    truths = [truth(lab, k * TRUTH_STEP_S) for k in range(int(seconds / TRUTH_STEP_S))]
    cycles = [telemetry(lab, k, k * PERIOD_S + 0.005) for k in range(int(seconds / PERIOD_S))]
    return sorted(truths + cycles, key=lambda m: m.stamp)


def heard(messages: list, seed: int) -> list:
    """The same messages as another process hears them: each stream in its own order, the two
    interleaved with delays of up to 300 ms (a starved subscriber)."""
    rng = random.Random(seed)
    arrival = [m.stamp + rng.uniform(0.0, 0.3) for m in messages]
    by_stream: dict[type, list[float]] = {}
    for m, t in zip(messages, arrival, strict=True):
        by_stream.setdefault(type(m), []).append(t)
    ordered = {kind: sorted(times) for kind, times in by_stream.items()}  # FIFO per publisher
    index = dict.fromkeys(ordered, 0)
    timed = []
    for m in messages:
        kind = type(m)
        timed.append((ordered[kind][index[kind]], m))
        index[kind] += 1
    return [m for _, m in sorted(timed, key=lambda pair: pair[0])]


def rows_of(lab: Lab, messages: list) -> dict[str, np.ndarray]:
    builder = TraceBuilder(lab, source="truth")
    for message in messages:
        builder.add(message)
    return builder.trace()


def test_each_cycle_gets_the_truth_stamped_last_before_it(lab: Lab) -> None:
    trace = rows_of(lab, stream(lab))
    for k, t in enumerate(trace["t"]):
        stamp = t + 0.005
        expected = 0.1 + TRUTH_STEP_S * np.floor(round(stamp / TRUTH_STEP_S, 9))
        assert trace["poses"][k, 0, 0] == pytest.approx(expected), k


@pytest.mark.parametrize("seed", range(5))
def test_the_rows_do_not_depend_on_how_the_streams_interleave(lab: Lab, seed: int) -> None:
    in_order = rows_of(lab, stream(lab))
    shuffled = rows_of(lab, heard(stream(lab), seed))
    for key in ("t", "poses", "target", "wheel_applied", "p_velocity"):
        np.testing.assert_array_equal(in_order[key], shuffled[key], err_msg=key)


def test_a_cycle_waits_for_the_truth_after_it_and_trace_counts_those_paired_early(
    lab: Lab,
) -> None:
    builder = TraceBuilder(lab, source="truth")
    assert builder.add(truth(lab, 0.0)) == []
    assert builder.add(telemetry(lab, 0, 0.005)) == []  # a later truth may still be on its way
    rows = builder.add(truth(lab, 0.02))
    assert len(rows) == 1 and rows[0]["poses"][0, 0] == pytest.approx(0.1)
    builder.add(telemetry(lab, 1, 0.075))
    trace = builder.trace()  # the run ends before the truth after the second cycle
    assert len(trace["t"]) == 2 and builder.unsettled == 1
