"""The same experiment on the emulated lab: the rendezvous example through nsblab.Experiment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

import nsblab
from nsblab.config.schema import Mission as MissionSpec
from nsblab.errors import UserError
from nsblab.system.lab import EmulatedLab
from tests.support.examples import example

pytestmark = pytest.mark.slow  # real processes or wall-clock waits


def test_same_keys_offline_and_emulated(tmp_path: Path) -> None:
    run = example("rendezvous_obstacle")
    offline = run.main()
    emulated = run.main("emulated", out=tmp_path)
    assert emulated.where == "emulated"
    assert set(emulated.trace) == set(offline.trace)
    for key, value in offline.trace.items():
        live = emulated.trace[key]
        assert live.dtype.kind == value.dtype.kind, key
        assert live.shape[1:] == value.shape[1:] or live.ndim == 0, key
    for key in ("state_names", "task_names", "robot_ids"):
        assert np.array_equal(emulated.trace[key], offline.trace[key]), key
    assert set(emulated.summary) == set(offline.summary)
    assert np.isfinite(emulated.trace["entrapment_error"]).all()  # from the telemetry
    phases = emulated.summary["phases"]
    assert [p["name"] for p in phases] == ["meet", "done"]
    assert phases[0]["ended_by"] == offline.summary["phases"][0]["ended_by"]
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["phases"][0]["name"] == "meet"


def test_the_lab_place_drives_the_running_labs_mission(tmp_path: Path) -> None:
    """where="lab" reaches a running lab by its name (here an emulated one) and records the
    poses its cameras saw; a mission the lab's controller does not run is refused."""
    mission = {
        "duration_s": 20,
        "phases": [{"name": "sit", "until": {"timeout_s": 2.0}}, {"name": "end"}],
    }
    lab_file = tmp_path / "lab.yaml"
    experiment = nsblab.Experiment("paper")
    _lab, data = experiment.with_mission(mission)
    lab_file.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    with EmulatedLab(tmp_path / "run", lab_file) as running:
        here = nsblab.Experiment(running.lab_path)
        with pytest.raises(UserError, match=r"has phases \['sit', 'end'\], not \['entrapping'"):
            here.run(MissionSpec().model_dump(mode="json"), where="lab")
        result = here.run(where="lab", stop_when_done=0.5)
    assert result.where == "lab"
    assert [p["name"] for p in result.summary["phases"]] == ["sit", "end"]
    assert result.summary["phases"][0]["ended_by"] == ["2 s"]  # its timeout, not the run's stop
    assert result.trace["poses"].shape[1:] == (len(running.lab.robots), 3)
