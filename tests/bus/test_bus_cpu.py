"""The CPU every node reports in its stats, and the cores computed from two reports."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable

import pytest

from nsblab.bus import Bus
from nsblab.bus.cpu import (
    budget,
    budget_part,
    cores_between,
    cores_line,
    cores_report,
    pid_cpu_s,
    process_cpu_s,
    process_wall_s,
    sample_of,
)
from nsblab.bus.messages import NodeStats, decode
from nsblab.config import Lab

BURN = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.4: pass\n"


def busy(seconds: float) -> None:
    start = time.process_time()
    while time.process_time() - start < seconds:
        pass


def test_own_cpu_grows_by_the_work_done_and_wall_by_the_time() -> None:
    cpu, wall = process_cpu_s(), process_wall_s()
    busy(0.2)
    time.sleep(0.1)
    assert process_cpu_s() - cpu == pytest.approx(0.2, abs=0.05)
    assert process_wall_s() - wall >= 0.29  # /proc/uptime has 10 ms steps


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_child_process_cpu_is_read_from_proc() -> None:
    child = subprocess.Popen([sys.executable, "-c", BURN + "time.sleep(30)\n"])
    try:
        deadline = time.monotonic() + 20
        while (pid_cpu_s(child.pid) or 0.0) < 0.4 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert 0.4 <= pid_cpu_s(child.pid) < 1.5  # interpreter start-up and the 0.4 s burn
    finally:
        child.kill()
        child.wait()
    assert pid_cpu_s(child.pid) is None  # gone


def test_cores_between_two_samples_per_budget_part() -> None:
    first = {"emulator": (1.0, 10.0), "camera-left": (2.0, 10.0), "gone": (1.0, 10.0)}
    last = {"emulator": (1.5, 20.0), "camera-left": (4.0, 20.0), "driver-1": (0.3, 3.0)}
    cores = cores_between(first, last)
    assert cores == pytest.approx({"emulator": 0.05, "camera-left": 0.2, "driver-1": 0.1})
    assert budget(cores) == pytest.approx({"cameras": 0.2, "driver": 0.1, "emulator": 0.05})
    report = cores_report(first, last)
    assert report == {"total": 0.35, "nodes": {"cameras": 0.2, "driver": 0.1, "emulator": 0.05}}
    assert cores_line(report, 0.8) == (
        "cpu 0.35 core (cameras 0.20, driver 0.10, emulator 0.05); goal ≤ 0.8"
    )


@pytest.mark.parametrize(
    ("name", "part"),
    [
        ("camera-left", "cameras"),
        ("driver", "driver"),
        ("driver-12", "driver"),
        ("hub", "supervisor"),
        ("router", "hub"),
        ("monitor-4242", "monitor"),
        ("vision", "vision"),
    ],
)
def test_budget_parts(name: str, part: str) -> None:
    assert budget_part(name) == part


def test_an_older_nodes_stats_still_validate() -> None:
    old = b'{"v": 1, "kind": "node_stats", "node": "vision", "stamp": 1.0, "received": {"a": 3}}'
    stats = decode(old, NodeStats)
    assert stats.cpu_s is None and stats.wall_s is None and stats.children == {}


def test_every_node_answers_its_cpu_and_its_childrens(
    make_lab: Callable[..., Lab], open_bus: Callable[..., Bus], endpoint, wait_for
) -> None:
    lab = make_lab()
    rendezvous = endpoint()
    a = open_bus(lab, "emulator", listen=[rendezvous])
    b = open_bus(lab, "controller", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
    a.report_children(lambda: {"camera-left": 1.5, "camera-right": None})
    assert b.wait_queryable(b.keys.stats("emulator"), 5.0)
    assert wait_for(lambda: len(b.all_stats()) == 2)
    reports = {r.node: r for r in b.all_stats()}
    assert reports["emulator"].children == {"camera-left": 1.5}  # an unreadable one left out
    assert reports["controller"].children == {}
    for report in reports.values():  # one process: both report its CPU and age
        assert 0 < report.cpu_s <= process_cpu_s()
        assert 0 < report.wall_s <= process_wall_s() + 0.02


@pytest.mark.slow  # two real processes (one spinning a core) and 1.3 s of wall clock
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_busy_helper_reports_more_cores_than_an_idle_one(
    make_lab: Callable[..., Lab], open_bus: Callable[..., Bus], endpoint, wait_for
) -> None:
    """Through a node's stats as the lab reads them: its helper processes' CPU, two rounds."""
    spin = "while True: pass\n"
    idle = "import time\ntime.sleep(60)\n"
    helpers = {
        name: subprocess.Popen([sys.executable, "-c", code])
        for name, code in (("camera-busy", spin), ("camera-idle", idle))
    }
    try:
        lab = make_lab()
        rendezvous = endpoint()
        node = open_bus(lab, "emulator", listen=[rendezvous])
        node.report_children(lambda: {n: pid_cpu_s(p.pid) for n, p in helpers.items()})
        reader = open_bus(lab, "hub", listen=["tcp/127.0.0.1:0"], connect=[rendezvous])
        assert reader.wait_queryable(reader.keys.stats("emulator"), 5.0)
        time.sleep(0.3)  # both interpreters past their start-up
        first = sample_of(reader.all_stats())
        time.sleep(1.0)
        last = sample_of(reader.all_stats())
    finally:
        for process in helpers.values():
            process.kill()
            process.wait()
    cores = cores_between(first, last)
    assert cores["camera-idle"] < 0.05
    assert cores["camera-busy"] > cores["camera-idle"] + 0.1  # a share of a core, even on a busy PC
    assert cores["camera-busy"] <= 1.05  # one thread: never more than one core
