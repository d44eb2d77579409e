"""How long ``nsblab check`` takes on the emulated lab's hardware, healthy and with each fault.

The emulator node alone stands in for the robots and cameras (as in tests/system/test_check.py);
each round runs ``nsblab check --json`` as a fresh process — imports, the 0.5 s liveliness wait,
the links, the 3 s camera window, the e-stop — and prints its wall time, its exit code and the
lines that were not ok. The issue's budget is 15 s per check.

    OMP_NUM_THREADS=1 flock /tmp/nsblab-live.lock python bench/check.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import yaml

from nsblab.bus.messages import SimFault, SimScene
from nsblab.config import load_config
from nsblab.system.lab import EmulatedLab
from nsblab.system.supervisor import nsblab_command
from nsblab.system.virtual import calibrate_virtual

BUDGET_S = 15.0
FAULTS: list[tuple[str, dict[str, Any]]] = [
    ("healthy", {}),
    ("dead link (robot 3)", {"fault": SimFault(robot=3, disconnect_for_s=60, by="bench")}),
    ("dark camera (left)", {"scene": SimScene(dark=["left"], by="bench")}),
    ("silent camera (right)", {"scene": SimScene(silent=["right"], by="bench")}),
    ("covered marker (robot 2)", {"scene": SimScene(covered=[2], by="bench")}),
]


def calibrated_lab_file(lab: EmulatedLab) -> None:
    """Each virtual camera's fit saved beside the lab file and named in it."""
    data = yaml.safe_load(lab.lab_path.read_text(encoding="utf-8"))
    for camera, calibration in calibrate_virtual(load_config(lab.lab_path)).items():
        calibration.save(lab.run_dir / f"{camera}.yaml")
    for camera in data["cameras"]:
        camera["calibration"] = f"{camera['id']}.yaml"
    lab.lab_path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


def one_check(lab_path: Path) -> tuple[float, dict[str, Any]]:
    started = time.perf_counter()
    done = subprocess.run(
        nsblab_command("check", "--config", str(lab_path), "--json"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    seconds = time.perf_counter() - started
    if not done.stdout:
        raise SystemExit(f"nsblab check gave no report (exit {done.returncode}): {done.stderr}")
    return seconds, json.loads(done.stdout)


def stage(lab: EmulatedLab, fault: SimFault | None = None, scene: SimScene | None = None) -> None:
    bus = lab.bus
    if fault is not None:
        bus.wait_queryable(bus.keys.sim_fault, 5.0)
        bus.request(bus.keys.sim_fault, fault, SimFault)
    if scene is not None:
        bus.wait_queryable(bus.keys.sim_scene, 5.0)
        bus.request(bus.keys.sim_scene, scene, SimScene)


def undo(lab: EmulatedLab, fault: SimFault | None = None, scene: SimScene | None = None) -> None:
    if fault is not None:
        stage(lab, fault=SimFault(robot=fault.robot, reconnect=True, by="bench"))
    if scene is not None:
        stage(lab, scene=SimScene(by="bench"))


def main() -> int:
    run = Path(tempfile.mkdtemp(prefix="bench-check-"))
    lab = EmulatedLab(
        run, "paper", nodes=("emulator",), node_args={"emulator": ["--frames", "raw"]}, claim=False
    )
    calibrated_lab_file(lab)
    with lab:
        while not all(Path(r.link).exists() for r in lab.lab.robots):
            time.sleep(0.05)
        for name, injected in FAULTS:
            stage(lab, **injected)
            try:
                seconds, report = one_check(lab.lab_path)
            finally:
                undo(lab, **injected)
            red = [f"{x['item']} {x['status']}" for x in report["lines"] if x["status"] != "ok"]
            print(
                f"check {name}: {seconds:.1f} s ({BUDGET_S:.0f} s budget), exit {report['exit']}, "
                f"{len(report['lines'])} lines" + (f"; not ok: {', '.join(red)}" if red else "")
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
