"""A user task written from docs/tasks.md alone, named in a lab file, runs in the emulated lab:
the controller node imports it from the lab file's folder, its error falls, no node fails."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from nsblab.system.lab import EmulatedLab
from tests.controller.test_task_plugins import lab_from_the_guide
from tests.support.probe import Observer, wait_until

pytestmark = pytest.mark.slow  # real processes and wall-clock waits


def test_the_guide_task_runs_in_the_emulated_lab(tmp_path: Path) -> None:
    source = tmp_path / "my-lab"
    source.mkdir()
    lab_file = lab_from_the_guide(source)
    run = tmp_path / "run"
    with EmulatedLab(run, lab_file) as lab:
        seen = Observer(lab.bus)
        start = time.time()
        assert lab.mission("start").state == "entrapping"
        wait_until(lambda: len(seen.telemetry_since(start)) > 0, 10, "telemetry")
        time.sleep(10.0)
        telemetry = seen.telemetry_since(start)
        assert lab.supervisor.failure is None
        assert set(lab.nodes) <= lab.alive
    assert telemetry[-1].tasks == ["obstacle_avoidance", "Tether"]
    errors = np.array([t.task_errors[1] for t in telemetry])
    assert errors[0] > 0.1 and errors[-1] < 0.02, (errors[0], errors[-1])
    assert str(source / "task_template.py") in (run / "lab.yaml").read_text()  # made absolute
