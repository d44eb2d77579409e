"""A user's own lab, task and mission, written from docs/tasks.md and docs/missions.md alone, in a
folder of their own, the commands run from another folder (issue 20): task files are relative to
the file that names them, a lab extends a built-in one, --set changes one field, a task of the
wrong shape is one line, a task file imports a module beside it, and no runtime folder is named
like the package."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import nsblab
from nsblab.bus import address
from nsblab.cli import main as cli_main
from nsblab.config import load_config
from nsblab.config.loader import ConfigError, builtin_configs
from nsblab.controller.controller import Controller
from nsblab.controller.node import check_tasks_at_start
from nsblab.controller.tasks.base import TaskShapeError
from nsblab.errors import UserError
from nsblab.sim_backend.emulate_command import LINKS_DIR
from tests.support import user_lab

MISSIONS_GUIDE = user_lab.MISSIONS_GUIDE
TASKS_GUIDE = user_lab.TASKS_GUIDE
WRONG_JACOBIAN = user_lab.WRONG_JACOBIAN
wrong_jacobian = user_lab.wrong_jacobian


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path]:
    return user_lab.folders(tmp_path)


def nsblab_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "nsblab", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def nsblab_main(capsys, monkeypatch, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """The command run in this process (``nsblab.cli.main``) from ``cwd``: cheaper than a
    subprocess, the same code from argument parsing to the exit code."""
    monkeypatch.chdir(cwd)
    capsys.readouterr()
    code = cli_main(list(args))
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(["nsblab", *args], code, out, err)


def one_error_line(done: subprocess.CompletedProcess[str]) -> str:
    """The single stderr line of a command that failed with exit code 2."""
    assert done.returncode == 2, (done.returncode, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    return lines[0]


# --- 1, 2: a task file is relative to the file that names it ----------------------------------


def test_sim_runs_a_mission_files_task_from_beside_the_mission(folders) -> None:
    lab, elsewhere = folders
    mission = os.path.relpath(lab / "tether-mission.yaml", elsewhere)
    done = nsblab_cli(
        "sim", "--config", "paper", "--mission", mission, "--duration", "6", "--no-figures",
        "--out", "run", cwd=elsewhere,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    trace = np.load(elsewhere / "run" / "trace.npz")
    assert list(trace["task_names"]) == ["obstacle_avoidance", "Tether"]
    states = [str(trace["state_names"][k]) for k in trace["state"]]
    assert "tether" in states and states[-1] == "rest"  # errors_below on Tether ended it
    tether = trace["errors"][:, 1]
    assert tether[0] > 0.05 and np.nanmin(tether) < 0.01


def test_sim_runs_a_lab_files_task_from_another_folder(folders) -> None:
    _, elsewhere = folders
    done = nsblab_cli(
        "sim", "--config", "../lab/tether.yaml", "--duration", "2", "--no-figures", "--out", "run",
        cwd=elsewhere,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    trace = np.load(elsewhere / "run" / "trace.npz")
    assert list(trace["task_names"]) == ["obstacle_avoidance", "Tether"]
    assert list(trace["robot_ids"]) == [1, 2, 3, 4, 5, 6]  # the paper lab's, from base: paper


def test_the_api_writes_absolute_task_files_for_its_run_folder(folders, monkeypatch) -> None:
    """What an emulated run copies into its run folder names the task files absolutely."""
    lab, elsewhere = folders
    monkeypatch.chdir(elsewhere)
    experiment = nsblab.Experiment("../lab/tether.yaml")
    _lab, data = experiment.with_mission("../lab/tether-mission.yaml")
    phase_types = [t["type"] for t in data["mission"]["phases"][0]["tasks"]]
    assert phase_types[1] == f"{lab / 'task_template.py'}:Tether"
    assert data["controller"]["tasks"][1]["type"] == f"{lab / 'task_template.py'}:Tether"
    copy = elsewhere / "copy" / "lab.yaml"
    copy.parent.mkdir()
    copy.write_text(yaml.safe_dump(data), encoding="utf-8")
    assert load_config(copy).mission.phases[0].tasks[1].label == "Tether"


def test_a_missing_task_file_is_one_line_naming_it(folders, monkeypatch, capsys) -> None:
    lab, elsewhere = folders
    (lab / "task_template.py").unlink()
    monkeypatch.chdir(elsewhere)
    with pytest.raises(ConfigError) as caught:
        nsblab.Experiment("../lab/tether.yaml")
    assert str(caught.value) == (
        f"tether.yaml: controller.tasks[1].type: no such task file {lab / 'task_template.py'}"
        " (for class Tether)"
    )
    done = nsblab_main(capsys, monkeypatch, "sim", "--mission", "../lab/tether-mission.yaml",
                       cwd=elsewhere)  # fmt: skip
    assert one_error_line(done) == (
        "nsblab sim: error: tether-mission.yaml: mission.phases[0].tasks[1].type: no such task "
        f"file {lab / 'task_template.py'} (for class Tether)"
    )


# --- 3: a task of the wrong shape -------------------------------------------------------------


def test_a_wrong_jacobian_is_one_line_in_sim(folders, monkeypatch, capsys) -> None:
    lab, elsewhere = folders
    wrong_jacobian(lab)
    done = nsblab_main(capsys, monkeypatch, "sim", "--config", "../lab/tether.yaml",
                       "--no-figures", cwd=elsewhere)  # fmt: skip
    line = one_error_line(done)
    assert line.startswith(f"nsblab sim: error: {WRONG_JACOBIAN}, expected (1, 12)"), line


def test_a_wrong_jacobian_is_one_error_in_the_api_and_stops_the_controller_node(folders) -> None:
    lab, _ = folders
    wrong_jacobian(lab)
    experiment = nsblab.Experiment(lab / "tether.yaml")
    with pytest.raises(UserError, match=re.escape(WRONG_JACOBIAN)):
        experiment.run(where="offline", duration_s=1.0)
    with pytest.raises(TaskShapeError, match=re.escape(WRONG_JACOBIAN)):
        check_tasks_at_start(Controller(experiment.lab), experiment.lab)  # the node's first act


@pytest.mark.parametrize(
    ("method", "returns", "expected"),
    [
        (
            "value",
            "np.zeros((1, 1))",
            "value() returned shape (1, 1), expected (m,): one entry per row of σ",
        ),
        (
            "desired",
            "np.zeros(3)",
            "desired() returned shape (3,), expected a scalar or (1,) as value()",
        ),
        (
            "desired_rate",
            "np.zeros(2)",
            "desired_rate() returned shape (2,), expected (1,) or None",
        ),
    ],
)
def test_every_method_of_the_wrong_shape_is_named(
    folders, method: str, returns: str, expected: str
) -> None:
    lab, _ = folders
    extra = f"\n    def {method}(self, f: Formation):\n        return {returns}\n"
    path = lab / "task_template.py"
    path.write_text(path.read_text(encoding="utf-8") + extra, encoding="utf-8")
    lab_config = load_config(lab / "tether.yaml")
    with pytest.raises(TaskShapeError) as caught:
        check_tasks_at_start(Controller(lab_config), lab_config)
    assert str(caught.value) == f"task 'Tether' (class Tether in task_template.py): {expected}"


# --- 7: labels and modules beside a task file -------------------------------------------------


def test_a_task_file_imports_a_module_beside_it_without_keeping_its_folder(
    folders, monkeypatch
) -> None:
    """docs/tasks.md, "Modules beside a task file"."""
    lab, elsewhere = folders
    module = "tether_geometry_for_test"
    (lab / f"{module}.py").write_text("LENGTH_M = 0.27\n", encoding="utf-8")
    path = lab / "task_template.py"
    text = path.read_text(encoding="utf-8").replace(
        "from nsblab.config.tasks import TaskParams\n",
        f"from nsblab.config.tasks import TaskParams\nfrom {module} import LENGTH_M\n",
    )
    path.write_text(text.replace("default=0.3, gt=0", "default=LENGTH_M, gt=0"), encoding="utf-8")
    data = yaml.safe_load((lab / "tether.yaml").read_text(encoding="utf-8"))
    del data["controller"]["tasks"][1]["length_m"]
    (lab / "tether.yaml").write_text(yaml.safe_dump(data), encoding="utf-8")
    monkeypatch.chdir(elsewhere)
    before = list(sys.path)
    try:
        assert load_config("../lab/tether.yaml").controller.tasks[1].length_m == 0.27
    finally:
        sys.modules.pop(module, None)
    assert sys.path == before  # the lab folder is not left on the path


def test_a_tasks_label_is_its_name_else_class_or_builtin_type(folders) -> None:
    """docs/tasks.md and docs/missions.md: a plug-in's label is its class name, a built-in's
    its type, a ``name`` replaces either; errors_below uses the label."""
    lab, _ = folders
    config = load_config("paper", mission=lab / "tether-mission.yaml")
    assert [t.label for t in config.mission.phases[0].tasks] == ["obstacle_avoidance", "Tether"]
    data = yaml.safe_load((lab / "tether-mission.yaml").read_text(encoding="utf-8"))
    data["phases"][0]["tasks"][1]["name"] = "leash"
    (lab / "named.yaml").write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_config("paper", mission=lab / "named.yaml")
    assert str(caught.value) == (
        "named.yaml: mission.phases[0].until.errors_below.Tether: no task 'Tether' in this phase "
        "(tasks: obstacle_avoidance, leash)"
    )
    for guide in (TASKS_GUIDE, MISSIONS_GUIDE):
        assert "class name" in guide.read_text(encoding="utf-8"), guide


# --- 8: extending a built-in lab, --set ---------------------------------------------------------


def test_a_based_lab_is_the_paper_lab_with_its_own_fields_on_top(folders) -> None:
    lab, _ = folders
    mine, paper = load_config(lab / "tether.yaml"), load_config("paper")
    assert mine.lab == "tether" and mine.robots == paper.robots and mine.cameras == paper.cameras
    assert [t.label for t in mine.controller.tasks] == ["obstacle_avoidance", "Tether"]
    assert mine.controller.radius_m == paper.controller.radius_m  # merged, not replaced
    assert mine.mission == paper.mission


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("base: papr\n", "lab.yaml: base: 'papr' is neither a lab file beside it nor a built-in"),
        (
            "base: paper\ncontroller: {radus_m: 0.3}\n",
            "lab.yaml: controller.radus_m: unknown field",
        ),
        ("base: paper\ncontroller: {radius_m: -1}\n", "lab.yaml: controller.radius_m: must be > 0"),
        ("base: lab.yaml\n", "lab.yaml: base: 'lab.yaml' leads back to itself"),
        ("base: [paper]\n", "lab.yaml: base: must be a built-in lab name or a lab file path"),
    ],
)
def test_a_bad_based_lab_names_its_file_and_field(tmp_path: Path, text: str, error: str) -> None:
    (tmp_path / "lab.yaml").write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_config(tmp_path / "lab.yaml")
    assert str(caught.value).startswith(error), str(caught.value)


def test_a_base_may_be_a_lab_file_beside_it(tmp_path: Path) -> None:
    (tmp_path / "site.yaml").write_text("base: paper\nlab: site\nperiod_s: 0.08\n")
    (tmp_path / "bench.yaml").write_text("base: site.yaml\ncontroller: {radius_m: 0.35}\n")
    bench = load_config(tmp_path / "bench.yaml")
    assert (bench.lab, bench.period_s, bench.controller.radius_m) == ("site", 0.08, 0.35)


def test_set_changes_one_field_and_names_a_bad_one(folders, monkeypatch, capsys) -> None:
    lab, elsewhere = folders
    shown = nsblab_main(
        capsys, monkeypatch, "config", "show", "../lab/tether.yaml",
        "--set", "controller.radius_m=0.35", "--set", "mission.duration_s=5", cwd=elsewhere,
    )  # fmt: skip
    assert shown.returncode == 0, shown.stderr
    data = yaml.safe_load(shown.stdout)
    assert data["controller"]["radius_m"] == 0.35 and data["mission"]["duration_s"] == 5
    assert data["controller"]["tasks"][1]["type"] == f"{lab / 'task_template.py'}:Tether"
    bad = nsblab_main(capsys, monkeypatch, "sim", "--config", "../lab/tether.yaml",
                      "--set", "controller.radius=0.3", cwd=elsewhere)  # fmt: skip
    assert one_error_line(bad) == (
        "nsblab sim: error: tether.yaml (with --set): controller.radius: unknown field"
    )
    malformed = nsblab_main(capsys, monkeypatch, "sim", "--set", "controller.radius_m",
                            cwd=elsewhere)  # fmt: skip
    assert "--set 'controller.radius_m': write FIELD=VALUE" in one_error_line(malformed)


def test_config_init_writes_a_lab_file_to_start_from(tmp_path: Path, monkeypatch, capsys) -> None:
    done = nsblab_cli("config", "init", "--from", "paper", "copy.yaml", cwd=tmp_path)
    assert done.returncode == 0, done.stderr  # as a user would, a process of its own
    (tmp_path / "copy.yaml").unlink()
    done = nsblab_main(capsys, monkeypatch, "config", "init", "--from", "paper", "copy.yaml",
                       cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    copy = tmp_path / "copy.yaml"
    assert copy.read_text(encoding="utf-8").startswith("# Copied from the built-in lab 'paper'")
    assert load_config(copy) == load_config("paper")
    again = nsblab_main(capsys, monkeypatch, "config", "init", "--from", "paper", "copy.yaml",
                        cwd=tmp_path)  # fmt: skip
    assert "copy.yaml: exists already; not overwritten" in one_error_line(again)
    based = nsblab_main(capsys, monkeypatch, "config", "init", "--base", "mine.yaml", cwd=tmp_path)
    assert based.returncode == 0, based.stderr
    mine = load_config(tmp_path / "mine.yaml")
    assert mine.lab == "my-paper" and mine.robots == load_config("paper").robots


# --- 4: no runtime folder named like the package ---------------------------------------------


def link_paths() -> list[str]:
    files = [*builtin_configs().values(), *user_lab.ROOT.glob("examples/*/*.yaml")]
    return [
        robot["link"]
        for path in files
        for robot in (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("robots", [])
        if "link" in robot
    ]


def test_no_link_or_runtime_folder_is_named_like_the_package(tmp_path: Path, monkeypatch) -> None:
    links = link_paths()
    assert any("nsblab-links/paper" in link for link in links)
    for link in links:
        assert "nsblab" not in Path(link).parts, link
    assert LINKS_DIR.name != "nsblab"
    monkeypatch.delenv(address.ENV_RUNTIME_DIR, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert address.runtime_dir().parent == tmp_path and address.runtime_dir().name != "nsblab"
