"""User tasks as plug-ins: written from docs/tasks.md alone, named in a lab file, validated like
the rest of the file, run offline; the dense default path against the structured one."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from nsblab.config import load_config
from nsblab.config.loader import BUILTIN_DIR, ConfigError, deep_merge
from nsblab.controller.controller import Controller
from nsblab.controller.dense import DenseController
from nsblab.controller.tasks import CentroidTask, Formation, Task
from nsblab.controller.tasks.base import robot_columns
from nsblab.experiments.offline import prepare, simulate

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "tasks.md"
TEMPLATE = ROOT / "examples" / "tasks" / "task_template.py"


def guide_blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", GUIDE.read_text(encoding="utf-8"), re.S)


def lab_from_the_guide(folder: Path, entry_changes: dict | None = None) -> Path:
    """The guide's task file and lab fragment, over the paper lab, in ``folder``."""
    (folder / "task_template.py").write_text(guide_blocks("python")[0], encoding="utf-8")
    fragment = yaml.safe_load(guide_blocks("yaml")[0])
    fragment["controller"]["tasks"][1].update(entry_changes or {})
    paper = yaml.safe_load((BUILTIN_DIR / "paper.yaml").read_text(encoding="utf-8"))
    data = deep_merge(paper, fragment)
    data["controller"]["tasks"] = fragment["controller"]["tasks"]
    path = folder / "tether.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def test_the_guide_shows_the_template() -> None:
    assert guide_blocks("python")[0] == TEMPLATE.read_text(encoding="utf-8")


def test_template_from_the_guide_runs_offline(tmp_path: Path) -> None:
    lab = load_config(lab_from_the_guide(tmp_path))
    entry = lab.controller.tasks[1]
    assert entry.name == "Tether" and entry.type == f"{tmp_path / 'task_template.py'}:Tether"
    result = simulate(prepare(lab, duration_s=10.0))
    names = list(result.trace["task_names"])
    assert names == ["obstacle_avoidance", "Tether"]
    error = result.trace["errors"][:, 1]
    assert error[0] > 0.1 and error[-1] < 0.01  # 0.15 m apart at the start, held at 0.3 m
    p = result.trace["p"][-1]
    assert abs(np.hypot(*(p[0] - p[1])) - 0.3) < 0.01


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"length_m": -1}, "tether.yaml: controller.tasks[1].length_m: must be > 0"),
        ({"lenght_m": 0.2}, "tether.yaml: controller.tasks[1].lenght_m: unknown field"),
        ({"robots": [1]}, "controller.tasks[1].robots: a tether needs exactly two robots"),
        ({"gain": 0}, "tether.yaml: controller.tasks[1].gain: must be > 0"),
        (
            {"type": "nope.py:Tether"},
            "tether.yaml: controller.tasks[1].type: no such task file ",
        ),
        (
            {"type": "task_template.py:Nope"},
            "task_template.py has no Nope",
        ),
        (
            {"type": "numpy:ndarray"},
            "controller.tasks[1].type: numpy:ndarray: not a task class",
        ),
        (
            {"type": "no_such_module_x:Tether"},
            "controller.tasks[1].type: 'no_such_module_x:Tether': cannot import",
        ),
        ({"type": "tether"}, "controller.tasks[1].type: unknown task type 'tether'; expected"),
    ],
)
def test_a_bad_user_entry_names_the_field(tmp_path: Path, changes: dict, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(lab_from_the_guide(tmp_path, changes))
    assert message in str(caught.value)


def test_a_package_task_is_named_module_colon_class(tmp_path: Path, monkeypatch) -> None:
    package = tmp_path / "mylab_tasks_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "tasks.py").write_text(guide_blocks("python")[0], encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    folder = tmp_path / "lab"
    folder.mkdir()
    path = lab_from_the_guide(folder, {"type": "mylab_tasks_pkg.tasks:Tether", "name": "tether"})
    lab = load_config(path)
    assert Controller(lab).task_names == ["obstacle_avoidance", "tether"]


def test_two_entries_of_one_type_need_different_names(tmp_path: Path) -> None:
    path = lab_from_the_guide(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["controller"]["tasks"].append(dict(data["controller"]["tasks"][1]))
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="task listed twice: Tether"):
        load_config(path)
    data["controller"]["tasks"][2]["name"] = "second tether"
    data["controller"]["tasks"][2]["robots"] = [3, 4]
    path.write_text(yaml.safe_dump(data))
    assert len(Controller(load_config(path)).tasks) == 3


def test_a_task_without_its_maths_is_refused_when_defined() -> None:
    with pytest.raises(TypeError, match="Half: define value\\(\\) and jacobian\\(\\), or"):

        class Half(Task):
            def value(self, f: Formation) -> np.ndarray:
                return f.points.ravel()


class DenseCentroid(Task):
    """The centroid task on the dense default path: σ = mean p_i, σ_d = c, σ̇_d = ċ."""

    def value(self, f: Formation) -> np.ndarray:
        return f.points.mean(axis=0)

    def desired(self, f: Formation) -> np.ndarray:
        return f.target

    def desired_rate(self, f: Formation) -> np.ndarray:
        return f.target_velocity

    def jacobian(self, f: Formation) -> np.ndarray:
        jac = np.zeros((2, 2 * f.size))
        columns = robot_columns(np.arange(f.size))
        jac[0, columns[:, 0]] = jac[1, columns[:, 1]] = 1.0 / f.size
        return jac


def test_a_dense_task_equals_the_structured_one(make_formation) -> None:
    f_poses = make_formation(np.random.default_rng(1), 7)
    points = f_poses[:, :2]
    f = Formation(points, points, np.array([0.8, 0.7]), np.array([0.01, 0.0]), np.zeros((0, 3)))
    dense, fast = DenseCentroid(2.0, 1e-3).linearize(f), CentroidTask(2.0, 1e-3).linearize(f)
    v = np.random.default_rng(2).normal(size=(7, 2))
    np.testing.assert_allclose(dense.velocity(), fast.velocity(), atol=1e-13)
    np.testing.assert_allclose(dense.project(v), fast.project(v), atol=1e-13)


def test_a_user_task_agrees_with_the_dense_reference_controller(tmp_path: Path) -> None:
    lab = load_config(lab_from_the_guide(tmp_path))
    poses = np.array([[r.start.x, r.start.y, r.start.theta] for r in lab.robots])
    target = np.array([0.8, 1.1])
    for projection in ("nested", "augmented"):
        fast = Controller(lab, projection=projection).step(poses, target)
        reference = DenseController(lab, projection=projection).step(poses, target)
        np.testing.assert_allclose(fast.p_velocity, reference.p_velocity, atol=1e-12)
