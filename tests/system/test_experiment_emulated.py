"""The same experiment on the emulated lab: the rendezvous example through nsblab.Experiment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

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
    phases = emulated.summary["phases"]
    assert [p["name"] for p in phases] == ["meet", "done"]
    assert phases[0]["ended_by"] == offline.summary["phases"][0]["ended_by"]
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["phases"][0]["name"] == "meet"
