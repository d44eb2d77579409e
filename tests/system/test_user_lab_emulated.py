"""A user's lab, task and mission from the guides, run on the emulated lab through
``nsblab.Experiment`` by a script started in another folder (issue 20): the copied lab file in
the run folder still finds the task files, a task of the wrong shape is one line (the controller
node refuses to start), and no temporary run folder is left behind either way."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.user_lab import WRONG_JACOBIAN, wrong_jacobian
from tests.support.user_lab import folders as user_folders

pytestmark = pytest.mark.slow  # real processes, in real time


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path]:
    return user_folders(tmp_path)


SCRIPT = """
import sys
import nsblab
from nsblab.errors import UserError

try:
    result = nsblab.Experiment("../lab/tether.yaml").run(
        "../lab/tether-mission.yaml", where="emulated", duration_s=float(sys.argv[1])
    )
except UserError as exc:
    print(f"error: {exc}")
    sys.exit(2)
print(*result.trace["task_names"])
"""


def run_script(elsewhere: Path, temp: Path, duration_s: float) -> subprocess.CompletedProcess:
    temp.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(temp)}
    return subprocess.run(
        [sys.executable, "-c", SCRIPT, str(duration_s)],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


def leftovers(temp: Path) -> list[str]:
    return sorted(p.name for p in temp.iterdir() if p.name.startswith("nsblab"))


def test_a_user_mission_runs_emulated_from_another_folder(folders, tmp_path: Path) -> None:
    _, elsewhere = folders
    done = run_script(elsewhere, tmp_path / "tmp", 6.0)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.split() == ["obstacle_avoidance", "Tether"]
    assert leftovers(tmp_path / "tmp") == []


def test_a_wrong_shape_fails_an_emulated_run_in_one_line_leaving_nothing(
    folders, tmp_path: Path
) -> None:
    lab, elsewhere = folders
    wrong_jacobian(lab)
    done = run_script(elsewhere, tmp_path / "tmp", 6.0)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1 and WRONG_JACOBIAN in lines[0], done.stdout
    assert lines[0].startswith("error: node controller failed (exit 2): "), lines[0]
    assert "Traceback" not in done.stderr, done.stderr
    assert leftovers(tmp_path / "tmp") == []
