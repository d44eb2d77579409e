"""Busy background processes for the benches' ``--load N``: what a browser or a recorder on a
lab PC asks of its cores, at normal priority, each in a session of its own."""

from __future__ import annotations

import subprocess
import sys

# A busy process at normal priority: never real-time, whatever the bench itself runs at.
BUSY = (
    "import os; os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)); "
    "os.setpriority(os.PRIO_PROCESS, 0, 0)\nwhile True: pass"
)


def start_load(n: int) -> list[subprocess.Popen]:
    """N busy processes, each in a session of its own as another program's would be (with
    autogroup scheduling the kernel shares the CPU between sessions first)."""
    return [
        subprocess.Popen([sys.executable, "-c", BUSY], start_new_session=True) for _ in range(n)
    ]


def stop_load(load: list[subprocess.Popen]) -> None:
    for process in load:
        process.kill()
    for process in load:
        process.wait()
