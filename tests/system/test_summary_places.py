"""Issue 20 item 5, live: an emulated run through ``nsblab.Experiment`` and ``nsblab demo``
write the summary keys an offline run writes (docs/summary.md), with the mission's real time."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
import yaml

import nsblab
from nsblab.bus.session import Bus
from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.experiments.live import LiveRecorder
from nsblab.experiments.metrics import SUMMARY_KEYS
from nsblab.system.experiment import _recorded
from nsblab.system.supervisor import nsblab_command

pytestmark = pytest.mark.slow  # real processes and wall-clock waits

SHORT = {
    "target_start": {"x": 0.80, "y": 1.10},
    "duration_s": 60,  # a cap: both runs end 1 s into "end" (a loaded machine starts late)
    "phases": [
        {"name": "sit", "until": {"timeout_s": 3.0}},
        {"name": "end", "until": "never"},
    ],
}


def test_offline_and_emulated_summaries_have_the_same_keys(tmp_path: Path) -> None:
    experiment = nsblab.Experiment("paper")
    offline = experiment.run(SHORT, stop_when_done=1.0)
    emulated = experiment.run(SHORT, where="emulated", out=tmp_path, stop_when_done=1.0)
    assert list(emulated.summary) == list(offline.summary) == list(SUMMARY_KEYS)
    assert list(emulated.summary["config"]) == list(offline.summary["config"])
    assert emulated.summary["config"]["where"] == "emulated"
    assert [p["name"] for p in emulated.summary["phases"]] == ["sit", "end"]
    assert emulated.summary["phases"][0]["ended_by"] == ["3 s"]
    assert any(e["event"] == "phase end" for e in emulated.summary["mission_events"])
    assert emulated.summary["loop"]["poses_received"] > 0
    # The mission's time, not rows × T: about 3 s of sit and 1 s of end, live.
    assert emulated.summary["simulated_s"] >= 3.5
    written = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert list(written) == list(SUMMARY_KEYS)


def test_the_demos_summary_has_the_same_keys(tmp_path: Path) -> None:
    lab = tmp_path / "lab.yaml"
    _lab, data = nsblab.Experiment("paper").with_mission(SHORT)
    lab.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    run, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = subprocess.run(  # from a folder of its own, as a user would
        nsblab_command("demo", "--config", str(lab), "--out", str(run)),
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    assert list(summary) == list(SUMMARY_KEYS)
    assert summary["config"]["mission"] == "the lab file's mission"
    assert [p["name"] for p in summary["phases"]] == ["sit", "end"]
    assert "mission done: its last phase, end, entered" in done.stdout
    last_lines = done.stdout.rsplit("mission done", 1)[1]  # the summary the demo prints
    assert "phase sit" in last_lines and "ended by 3 s" in last_lines
    assert "paper" not in last_lines and "entrapment" not in last_lines


def test_a_live_run_without_a_cycle(tmp_path: Path) -> None:
    """Poses that never come (a loaded PC's vision seconds behind, seen): the demo's summary
    still has every key, and ``Experiment.run`` says so in one line, not a traceback."""
    lab = load_config("paper")
    zenoh = lab.zenoh.model_copy(update={"listen": ["tcp/127.0.0.1:0"], "connect": []})
    lab = lab.model_copy(update={"zenoh": zenoh, "lab": "idle"})
    with Bus(lab, "idle") as bus:
        recorder = LiveRecorder(lab, bus)
        summary = recorder.write_run(tmp_path)
        with pytest.raises(UserError, match=r"^emulated run: no control cycle of the whole team"):
            _recorded(recorder, "emulated")
    assert list(summary) == list(SUMMARY_KEYS)
    assert summary["phases"] == [] and summary["notes"]
    written = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert list(written) == list(SUMMARY_KEYS)
    page = (Path(__file__).resolve().parents[2] / "docs" / "summary.md").read_text("utf-8")
    documented = set(re.findall(r"^\| `([a-z_.]+)`", page, flags=re.M))
    assert {f"loop.{key}" for key in summary["loop"]} <= documented
