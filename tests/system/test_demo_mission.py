"""``nsblab demo`` to ``done``: the paper's escort (its start, the target taken 15 cm instead of
40 cm) through the demo's own command, as a user runs it, judged on the run's summary — the
drivers' late-command counters, the pose sets' ``seq`` — and on the emulator's true world in
its trace (entrapment, where the target ended, how fast the robots really went)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from nsblab.config import load_config, resolve_config_path
from nsblab.system.supervisor import nsblab_command
from tests.support.probe import SHORT_MISSION

pytestmark = pytest.mark.slow  # real processes, a live lab for the whole mission

LATE_MAX = 0.02  # of the commands written: the pipeline fits inside the delay L


def short_paper_lab(folder: Path) -> Path:
    """The built-in paper lab with SHORT_MISSION's route, as a lab file a user could write."""
    data = yaml.safe_load(resolve_config_path("paper").read_text(encoding="utf-8"))
    data["mission"] = {**data["mission"], **SHORT_MISSION["mission"]}
    path = folder / "short-paper.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    folder = tmp_path_factory.mktemp("demo-mission")
    lab_file = short_paper_lab(folder)
    run_dir = folder / "run"
    done = subprocess.run(
        nsblab_command("demo", "--config", str(lab_file), "--out", str(run_dir)),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=240,
    )
    summary_path = run_dir / "summary.json"
    return {
        "exit": done.returncode,
        "output": done.stdout + done.stderr,
        "lab": load_config(lab_file),
        "summary": json.loads(summary_path.read_text()) if summary_path.exists() else {},
        "trace": dict(np.load(run_dir / "trace.npz")) if (run_dir / "trace.npz").exists() else {},
    }


def test_the_demo_runs_the_mission_to_done(demo: dict) -> None:
    assert demo["exit"] == 0, demo["output"][-3000:]
    assert "mission done: its last phase, done, entered" in demo["output"]
    summary = demo["summary"]
    assert [p["name"] for p in summary["phases"]] == ["entrapping", "escorting", "done"]
    assert summary["entrapment_time_s"] is not None
    assert summary["done_time_s"] > summary["entrapment_time_s"]


def test_the_target_ends_at_its_destination_in_the_true_world(demo: dict) -> None:
    trace, lab = demo["trace"], demo["lab"]
    goal = lab.mission.waypoints[-1]
    x, y = trace["target"][-1]
    assert abs(x - goal.x) < 0.02 and abs(y - goal.y) < 0.02, (x, y)
    v_max = min(r.v_max_m_s for r in lab.robots)
    speeds = trace["p_speed"]
    assert 0.5 * v_max < speeds.max() <= v_max + 1e-9  # it really drove, never too fast


def test_commands_are_held_for_their_instant_and_few_are_late(demo: dict) -> None:
    loop = demo["summary"]["loop"]
    late = loop["late_commands"]
    assert late["written"] > 0 and late["fraction"] <= LATE_MAX, late
    assert loop["stages_ms"]["held"]["median"] > 10, loop["stages_ms"]["held"]


def test_every_capture_instant_gives_a_pose_set_and_a_control_cycle(demo: dict) -> None:
    """No pose set lost (gaps in seq), and the loop answers at its period: control cycles of
    the mission (the trace's rows) per period of its span."""
    loop, trace, lab = demo["summary"]["loop"], demo["trace"], demo["lab"]
    assert loop["poses_lost"] <= 2, loop["poses_lost"]
    t = trace["t"]
    per_period = t.size / ((t[-1] - t[0]) / lab.period_s + 1)
    assert per_period >= 0.9, f"{per_period:.2f} control cycles per period"
