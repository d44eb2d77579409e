"""The CPU a process has used, as every node reports it in ``node/{name}/stats``.

A node's report is cumulative: ``cpu_s`` (user + system CPU seconds of all its threads since it
started), ``wall_s`` (wall seconds since it started) and ``children`` (the CPU seconds of
helper processes it owns, e.g. the emulator's camera processes). A rate is the difference of
two reports: ``cores = Δcpu_s / Δwall_s``, CPU seconds per wall second (1.0 = one busy core),
which machine load does not inflate the way it inflates wall-clock timings.

Linux reads ``/proc``; elsewhere the process's own CPU comes from ``time.process_time`` and its
age from the moment this module was imported, and children are not reported.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterable, Mapping
from typing import Any

from nsblab.bus.messages import NodeStats

LAB_GOAL_CORES = 0.8  # DESIGN.md's cost budget: the whole emulated paper lab
NODE_GOAL_CORES = 0.05  # … and each of emulator, driver, controller, supervisor and hub

_IMPORTED = time.monotonic()
_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01


def process_cpu_s() -> float:
    """CPU seconds (user + system, every thread) this process has used."""
    return time.process_time()


def process_wall_s() -> float:
    """Wall seconds since this process started (since this module's import without /proc)."""
    wall = pid_wall_s(os.getpid())
    return time.monotonic() - _IMPORTED if wall is None else wall


def pid_wall_s(pid: int) -> float | None:
    """Wall seconds since process ``pid`` started; None if it cannot be read."""
    started = _started_s(pid)
    if started is None:
        return None
    try:
        with open("/proc/uptime", encoding="ascii") as f:
            uptime = float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return max(uptime - started, 0.0)


def pid_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) process ``pid`` has used; None if it cannot be read."""
    fields = _stat_fields(pid)
    if fields is None:
        return None
    return (int(fields[11]) + int(fields[12])) * _TICK_S  # utime, stime (clock ticks)


def _started_s(pid: int) -> float | None:
    """Seconds after boot process ``pid`` started (``/proc/<pid>/stat`` field 22)."""
    fields = _stat_fields(pid)
    return None if fields is None else int(fields[19]) * _TICK_S


def _stat_fields(pid: int) -> list[str] | None:
    """``/proc/<pid>/stat`` from field 3 on (state); the name in parentheses may hold spaces."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2 :].split()
    return fields if len(fields) > 20 else None


# --- from reports to cores --------------------------------------------------------------------

_NUMBERED = re.compile(r"^(?P<kind>.+?)-\d+$")
# Parts of the lab's budget (DESIGN.md) that are not named after their process: the demo's own
# process holds the supervisor, the hub session and the recorder; a camera process counts with
# the cameras, however many there are.
_PARTS = {"hub": "supervisor", "router": "hub"}


def budget_part(name: str) -> str:
    """The budget line a process counts in: ``camera-left`` → cameras, ``driver-2`` → driver,
    ``hub`` (the lab's own process) → supervisor, ``router`` (a router process) → hub,
    anything else by its name."""
    if name.startswith("camera-") or name == "camera":
        return "cameras"
    if name in _PARTS:
        return _PARTS[name]
    numbered = _NUMBERED.match(name)
    return numbered["kind"] if numbered else name


Sample = Mapping[str, tuple[float, float]]  # process → (cpu_s, wall_s)


def cores_between(first: Sample, last: Sample) -> dict[str, float]:
    """Cores per process between two samples: ``(cpu₁ − cpu₀) / (wall₁ − wall₀)``.

    A process in ``last`` only (it started in between) or one that restarted (its wall went
    back) counts from its own start. One gone by ``last`` is left out: its CPU since ``first``
    is unknown.
    """
    cores: dict[str, float] = {}
    for name, (cpu, wall) in last.items():
        cpu0, wall0 = first.get(name, (0.0, 0.0))
        if wall < wall0 or cpu < cpu0:
            cpu0, wall0 = 0.0, 0.0
        if wall - wall0 > 0:
            cores[name] = max(cpu - cpu0, 0.0) / (wall - wall0)
    return cores


def budget(cores: Mapping[str, float]) -> dict[str, float]:
    """Cores per budget part (``budget_part``), largest first."""
    parts: dict[str, float] = {}
    for name, value in cores.items():
        part = budget_part(name)
        parts[part] = parts.get(part, 0.0) + value
    return dict(sorted(parts.items(), key=lambda item: -item[1]))


def sample_of(reports: Iterable[NodeStats]) -> dict[str, tuple[float, float]]:
    """(cpu_s, wall_s) per process from nodes' stats: each node, and each of its children at
    the node's wall time. A report without CPU figures (an older node) is left out."""
    sample: dict[str, tuple[float, float]] = {}
    for report in reports:
        if report.cpu_s is None or report.wall_s is None:
            continue
        sample[report.node] = (report.cpu_s, report.wall_s)
        for child, cpu in report.children.items():
            sample[child] = (cpu, report.wall_s)
    return sample


def cores_report(first: Sample, last: Sample) -> dict[str, Any]:
    """``{"total": cores, "nodes": {part: cores}}`` between two samples (3 decimals), what
    ``summary.json`` holds as ``loop.cpu_cores``."""
    parts = budget(cores_between(first, last))
    return {
        "total": round(sum(parts.values()), 3),
        "nodes": {part: round(value, 3) for part, value in parts.items()},
    }


def cores_line(report: Mapping[str, Any], goal: float | None = None) -> str:
    """``cpu 0.62 core (cameras 0.21, vision 0.18, …)``, with `` — goal ≤ 0.8`` when given."""
    nodes = ", ".join(f"{k} {v:.2f}" for k, v in report["nodes"].items())
    tail = "" if goal is None else f"; goal ≤ {goal:g}"
    return f"cpu {report['total']:.2f} core ({nodes or '—'}){tail}"
