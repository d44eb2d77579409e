"""A user's lab folder as docs/tasks.md and docs/missions.md lay it out (issue 20's tests)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TASKS_GUIDE = ROOT / "docs" / "tasks.md"
MISSIONS_GUIDE = ROOT / "docs" / "missions.md"
TEMPLATE = ROOT / "examples" / "tasks" / "task_template.py"
WRONG_JACOBIAN = "task 'Tether' (class Tether in task_template.py): jacobian() returned shape (2,)"


def block(guide: Path, language: str, containing: str) -> str:
    """The guide's first ``language`` code block that contains ``containing``."""
    blocks = re.findall(rf"```{language}\n(.*?)```", guide.read_text(encoding="utf-8"), re.S)
    return next(b for b in blocks if containing in b)


def folders(tmp_path: Path) -> tuple[Path, Path]:
    """``lab/`` as the guides lay it out (the task file, a lab file on the paper lab, a mission
    file) and ``elsewhere/``, the folder the commands run from."""
    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "task_template.py").write_text(TEMPLATE.read_text(encoding="utf-8"), encoding="utf-8")
    (lab / "tether.yaml").write_text(block(TASKS_GUIDE, "yaml", "base: paper"), encoding="utf-8")
    mission = block(MISSIONS_GUIDE, "yaml", "task_template.py:Tether")
    (lab / "tether-mission.yaml").write_text(mission, encoding="utf-8")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return lab, elsewhere


def wrong_jacobian(lab: Path) -> None:
    """The template's task with its Jacobian's row returned flat: shape (2,), not (1, 2l)."""
    text = TEMPLATE.read_text(encoding="utf-8")
    broken = text.replace("        return jac\n", "        return jac[0, :2]\n")
    assert broken != text
    (lab / "task_template.py").write_text(broken, encoding="utf-8")
