"""``nsblab demo`` run as a new user runs it, N times in a row: does the paper's mission hold?

Each run is the installed ``nsblab`` console script of this interpreter's environment (else
``python -m nsblab``) running ``nsblab demo --out <a temp folder>``, nothing else; with
``--load N``, N busy processes at normal priority run beside it (``bench/busy.py``, as a
browser or a recorder on a lab PC). From each run's ``summary.json`` the bench prints one line:

- mission done (and its time, s since the mission's start);
- entrapment time and its error against the offline simulation of the same lab *with the same
  actuation delay* L = ``controller.actuation_delay_s`` and compensation (the offline run is
  computed once, in this process: ``offline.prepare(lab, delay_s=L, compensation=…)``);
- late commands (% of the commands the drivers wrote);
- pose sets per period during the mission: control cycles answered (trace rows, one per pose
  set) over the mission's span in periods, rows / (span / T + 1);
- pose sets lost (gaps in ``seq``), the whole lab's CPU in cores (``loop.cpu_cores.total``,
  "n/a" while the nodes do not report it), capture → serial write median / p99.

Then the goals of issue #19, each counted over the runs, and the exit status is 1 if any run
misses one: the mission done; entrapment within 5 % of the offline run; late ≤ 0.5 %; pose sets
≥ 0.98 per period; none lost. The demo takes no seed: each run is the same command, as a user's
would be.

    OMP_NUM_THREADS=1 python bench/demo.py --runs 10
    OMP_NUM_THREADS=1 python bench/demo.py --runs 10 --load 1
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from busy import start_load, stop_load  # bench/busy.py, beside this script

from nsblab.config import Lab, load_config
from nsblab.experiments import offline

ENTRAPMENT_TOLERANCE = 0.05  # of the offline run's entrapment time
LATE_MAX = 0.005
POSE_SETS_MIN = 0.98  # per period
STOP_GRACE_S = 120.0  # start-up, the summary and the figures, beyond the mission's duration


@dataclass
class Run:
    """What one demo run did, from its exit code and ``summary.json``."""

    exit_code: int
    wall_s: float
    done_s: float | None
    entrapment_s: float | None
    late: float | None  # fraction of the commands written
    pose_sets: float | None  # per period, during the mission
    lost: int | None
    cpu_cores: float | None
    latency_ms: dict[str, float | None]
    ready_s: float | None  # from the command to "lab ready"
    wind_down_s: float | None  # from "mission done" to the exit (summary, figures, stop)

    def entrapment_error(self, offline_s: float) -> float | None:
        return None if self.entrapment_s is None else abs(self.entrapment_s / offline_s - 1)


MILESTONES = {"ready": "lab ready:", "done": "mission done"}  # the demo's own lines


def demo_command(out: Path, config: str) -> list[str]:
    """The console script a new user types, from this interpreter's environment."""
    script = Path(sys.executable).parent / "nsblab"
    base = [str(script)] if script.exists() else [sys.executable, "-m", "nsblab"]
    return [*base, "demo", "--config", config, "--out", str(out)]


def offline_entrapment(lab: Lab) -> float:
    """Entrapment time of the offline run with the lab's own delay and compensation, s."""
    setup = offline.prepare(
        lab,
        delay_s=lab.controller.actuation_delay_s,
        compensation=lab.controller.compensation,
        config_source=lab.lab,
    )
    entrapment = offline.simulate(setup, stop_when_done=1.0).summary["entrapment_time_s"]
    if entrapment is None:
        raise SystemExit(f"the offline run of {lab.lab!r} never entraps the target")
    return float(entrapment)


def pose_sets_per_period(run_dir: Path, period_s: float) -> float | None:
    """Control cycles of the mission (one per pose set answered) per period of its span."""
    path = run_dir / "trace.npz"
    if not path.exists():
        return None
    t = np.load(path)["t"]
    if t.size < 2:
        return None
    return float(t.size / (float(t[-1] - t[0]) / period_s + 1))


def one_run(out: Path, config: str, lab: Lab) -> Run:
    timeout = lab.mission.duration_s + STOP_GRACE_S
    started = time.monotonic()
    marks: dict[str, float] = {}  # when the demo printed its milestones, s after the start
    with (out.parent / f"{out.name}.log").open("w", encoding="utf-8") as log:
        demo = subprocess.Popen(
            demo_command(out, config),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        killer = threading.Timer(timeout, demo.kill)
        killer.start()
        assert demo.stdout is not None
        for line in demo.stdout:
            log.write(line)
            for mark, prefix in MILESTONES.items():
                if line.startswith(prefix):
                    marks.setdefault(mark, time.monotonic() - started)
        code = demo.wait()
        killer.cancel()
        code = -1 if code < 0 else code
    wall = time.monotonic() - started
    ready, done = marks.get("ready"), marks.get("done")
    summary_path = out / "summary.json"
    summary: dict[str, Any] = (
        json.loads(summary_path.read_text(encoding="utf-8")) if summary_path.exists() else {}
    )
    loop = summary.get("loop", {})
    cores = (loop.get("cpu_cores") or {}).get("total")
    return Run(
        exit_code=code,
        wall_s=wall,
        done_s=summary.get("done_time_s"),
        entrapment_s=summary.get("entrapment_time_s"),
        late=(loop.get("late_commands") or {}).get("fraction"),
        pose_sets=pose_sets_per_period(out, lab.period_s),
        lost=loop.get("poses_lost"),
        cpu_cores=None if cores is None else float(cores),
        latency_ms=loop.get("latency_ms") or {},
        ready_s=ready,
        wind_down_s=None if done is None else wall - done,
    )


def _num(value: float | None, fmt: str, scale: float = 1.0) -> str:
    return "—" if value is None else format(value * scale, fmt)


def run_line(k: int, run: Run, offline_s: float) -> str:
    done = f"yes {run.done_s:.2f} s" if run.done_s is not None else f"no (exit {run.exit_code})"
    error = run.entrapment_error(offline_s)
    cores = "n/a" if run.cpu_cores is None else f"{run.cpu_cores:.2f}"
    latency = run.latency_ms
    return (
        f"run {k:2d}: done {done:<12} entrapment {_num(run.entrapment_s, '.2f')} s "
        f"({_num(error, '+.1f', 100)} % vs offline)  late {_num(run.late, '.2f', 100)} %  "
        f"pose sets {_num(run.pose_sets, '.3f')}/T  lost {_num(run.lost, '.0f')}  "
        f"cpu {cores} cores  capture→write median {_num(latency.get('median'), '.0f')} / "
        f"p99 {_num(latency.get('p99'), '.0f')} ms  (ready in {_num(run.ready_s, '.1f')} s, "
        f"done → exit {_num(run.wind_down_s, '.1f')} s, {run.wall_s:.0f} s wall)"
    )


def spread(values: list[float | None]) -> str:
    """Median (min–max) of the values known."""
    known = sorted(v for v in values if v is not None)
    if not known:
        return "—"
    return f"median {float(np.median(known)):.1f} ({known[0]:.1f}–{known[-1]:.1f})"


def goals(runs: list[Run], offline_s: float) -> list[tuple[str, int]]:
    """Each goal of issue #19 and the number of runs that met it."""

    def count(met) -> int:
        return sum(1 for run in runs if met(run))

    def near(run: Run) -> bool:
        error = run.entrapment_error(offline_s)
        return error is not None and error <= ENTRAPMENT_TOLERANCE

    return [
        ("runs done", count(lambda r: r.done_s is not None)),
        (f"entrapment within {ENTRAPMENT_TOLERANCE:.0%} of offline", count(near)),
        (f"late ≤ {LATE_MAX:.1%}", count(lambda r: r.late is not None and r.late <= LATE_MAX)),
        (
            f"pose sets ≥ {POSE_SETS_MIN:g}",
            count(lambda r: r.pose_sets is not None and r.pose_sets >= POSE_SETS_MIN),
        ),
        ("none lost", count(lambda r: r.lost == 0)),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=10, metavar="N", help="demo runs (10)")
    parser.add_argument(
        "--load", type=int, default=0, metavar="N", help="N busy processes beside it (0)"
    )
    parser.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    parser.add_argument("--keep", type=Path, metavar="DIR", help="keep the run folders in DIR")
    args = parser.parse_args()
    if args.runs < 1:
        parser.error(f"--runs must be 1 or more, got {args.runs}")
    if args.load < 0:
        parser.error(f"--load must be 0 or more, got {args.load}")
    lab = load_config(args.config)
    offline_s = offline_entrapment(lab)
    delay_ms = lab.controller.actuation_delay_s * 1e3
    print(
        f"nsblab demo ×{args.runs}, --load {args.load}, lab {lab.lab!r}, L {delay_ms:.0f} ms "
        f"({lab.controller.compensation}); offline entrapment with that delay "
        f"{offline_s:.2f} s; {demo_command(Path('<tmp>'), args.config)}",
        flush=True,
    )
    folder = Path(tempfile.mkdtemp(prefix="bench-demo-", dir=args.keep))
    # The demo claims its lab's name: here, not beside a demo someone else runs on this machine.
    os.environ.setdefault("NSBLAB_RUNTIME_DIR", str(folder / "runtime"))
    busy = start_load(args.load)
    runs: list[Run] = []
    try:
        for k in range(1, args.runs + 1):
            runs.append(one_run(folder / f"run-{k}", args.config, lab))
            print(run_line(k, runs[-1], offline_s), flush=True)
    finally:
        stop_load(busy)
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)
        else:
            print(f"run folders and logs: {folder}")
    met = goals(runs, offline_s)
    print("summary: " + ", ".join(f"{name} {n}/{len(runs)}" for name, n in met))
    print(
        f"start to lab ready: {spread([r.ready_s for r in runs])} s; mission done to exit "
        f"(summary, figures, nodes stopped): {spread([r.wind_down_s for r in runs])} s"
    )
    return 0 if all(n == len(runs) for _, n in met) else 1


if __name__ == "__main__":
    sys.exit(main())
