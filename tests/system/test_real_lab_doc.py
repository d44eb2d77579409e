"""docs/real-lab.md, followed on the emulated lab: every ``nsblab`` command of its ``bash`` blocks
run in the doc's order, its hardware steps (``<!-- hw: NAME -->``) staged on the emulator.

The emulator node alone stands in for the hardware (robots on ptys, virtual cameras on
``sim://``); the doc's ``lab.yaml`` is the emulated lab's file with the cameras' calibration
paths set, as section 3 of the doc asks. Each command has a row in ``SCENARIO`` saying how it
runs and what it must give; a command in the doc without a row (or a row the doc lost) fails
the fast test.
"""

from __future__ import annotations

import math
import re
import shlex
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from nsblab.bus.messages import RefCard, SimScene
from nsblab.system.lab import EmulatedLab
from nsblab.system.supervisor import nsblab_command
from nsblab.vision.reference import load_reference
from tests.support.probe import Observer, first_still, wait_until
from tests.vision.test_calibration_charuco import _charuco_views

DOC = Path(__file__).resolve().parents[2] / "docs" / "real-lab.md"
HW = re.compile(r"<!--\s*hw:\s*([\w-]+)\s*-->")
FOREGROUND_TIMEOUT_S = 120


@dataclass(frozen=True)
class Step:
    """A doc step: a hardware step's name, or an ``nsblab`` command line."""

    kind: str  # "hw" or "command"
    text: str


def doc_steps(text: str) -> list[Step]:
    """The hardware markers and the ``nsblab`` lines of the bash blocks, in the doc's order."""
    steps, in_bash = [], False
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("```"):
            in_bash = not in_bash and stripped == "```bash"
            continue
        if in_bash and stripped.startswith("nsblab "):
            steps.append(Step("command", stripped))
        elif not in_bash:
            steps.extend(Step("hw", name) for name in HW.findall(line))
    return steps


# --- how each command runs --------------------------------------------------------------------


@dataclass(frozen=True)
class Expect:
    """What a doc command must do: its exit code and words of its output; ``background``
    commands (``nsblab run``) are left running for the ones after them."""

    code: int = 0
    says: tuple[str, ...] = ()
    background: bool = False


CALIBRATE = "nsblab calibrate --config lab.yaml --camera {cam} --image {cam}.png --reference "
CHARUCO_BOARDS = " ".join(f"board-{n}.png" for n in range(1, 11))
SCENARIO: dict[str, Expect] = {
    "nsblab khepera /dev/rfcomm0 version": Expect(says=("5.02",)),
    "nsblab markers --config lab.yaml --out sheets": Expect(
        says=("references.yaml", "camera left: 20 references fully in view")
    ),
    "nsblab capture --config lab.yaml --camera left --out left.png --frames 8": Expect(
        says=("left: 8 frames averaged",)
    ),
    "nsblab capture --config lab.yaml --camera right --out right.png --frames 8": Expect(
        says=("right: 8 frames averaged",)
    ),
    CALIBRATE.format(cam="left") + "sheets/references.yaml": Expect(says=("left.yaml",)),
    CALIBRATE.format(cam="right") + "sheets/references.yaml": Expect(says=("right.yaml",)),
    CALIBRATE.format(cam="left")
    + f"sheets/references.yaml --charuco {CHARUCO_BOARDS} --board 7x5 --square 0.04 "
    "--marker 0.03": Expect(says=("intrinsics from 10 ChArUco image(s)",)),
    "nsblab check --config lab.yaml": Expect(says=("all ok",)),
    "nsblab check --config lab.yaml --only links,estop --robots 1,2,3": Expect(
        says=("acknowledged by robot(s) 1, 2, 3 in", "all ok")
    ),
    "nsblab check --config lab.yaml --only cameras,markers": Expect(says=("target ", "all ok")),
    "nsblab run --config lab.yaml": Expect(background=True),
    "nsblab monitor --config lab.yaml --once": Expect(says=("seen by both",)),
    "nsblab mission --config lab.yaml start": Expect(says=("started",)),
    "nsblab estop --config lab.yaml": Expect(says=("e-stop engaged",)),
    "nsblab estop --config lab.yaml --reset": Expect(says=("reset",)),
}
HARDWARE = ("place-references", "charuco-stills", "clear-references")


def test_every_doc_command_is_exercised() -> None:
    steps = doc_steps(DOC.read_text(encoding="utf-8"))
    commands = [s.text for s in steps if s.kind == "command"]
    assert sorted(set(commands)) == sorted(SCENARIO), "a doc command without a test row, or back"
    assert len(commands) == len(set(commands)), "a command twice: give it its own row"
    assert sorted(s.text for s in steps if s.kind == "hw") == sorted(HARDWARE)


# --- the walkthrough --------------------------------------------------------------------------


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[EmulatedLab]:
    emulated = EmulatedLab(
        tmp_path,
        "paper",
        nodes=("emulator",),
        node_args={"emulator": ["--frames", "raw"]},
        claim=False,  # the doc's nsblab run claims it
    )
    data = yaml.safe_load(emulated.lab_path.read_text(encoding="utf-8"))
    for camera in data["cameras"]:
        camera["calibration"] = f"{camera['id']}.yaml"  # section 3: the lab file names them
    emulated.lab_path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    with emulated:
        links = [Path(r.link) for r in emulated.lab.robots]
        wait_until(lambda: all(link.exists() for link in links), 30, "the emulator's links")
        yield emulated


class Walkthrough:
    """The doc's steps on the emulated lab in ``folder`` (where lab.yaml is)."""

    def __init__(self, lab: EmulatedLab) -> None:
        self.lab = lab
        self.folder = lab.lab_path.parent
        self.seen = Observer(lab.bus)
        self.background: list[subprocess.Popen] = []
        self.hardware: dict[str, Callable[[], None]] = {
            "place-references": self.place_references,
            "charuco-stills": self.charuco_stills,
            "clear-references": lambda: self.stage(SimScene(by="doc")),
        }

    def argv(self, command: str) -> list[str]:
        words = shlex.split(command)[1:]
        robot_1 = self.lab.lab.robot(1).link  # the doc's /dev/rfcomm0
        return nsblab_command(*[robot_1 if w == "/dev/rfcomm0" else w for w in words])

    def run(self, command: str) -> None:
        expect = SCENARIO[command]
        if expect.background:
            self.background.append(
                subprocess.Popen(self.argv(command), cwd=self.folder, stdout=subprocess.DEVNULL)
            )
            return
        done = self.until_answered(command) if "monitor" in command else self.once(command)
        output = done.stdout + done.stderr
        assert done.returncode == expect.code, f"{command}: exit {done.returncode}\n{output}"
        for words in expect.says:
            assert words in output, f"{command}: {words!r} not in\n{output}"
        self.after(command)

    def once(self, command: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            self.argv(command),
            cwd=self.folder,
            capture_output=True,
            text=True,
            timeout=FOREGROUND_TIMEOUT_S,
        )

    def until_answered(self, command: str) -> subprocess.CompletedProcess:
        """The monitor, again until the lab that ``nsblab run`` brings up shows its robots."""
        deadline = time.monotonic() + 60
        while True:
            done = self.once(command)
            if done.returncode == 0 and self.shows_every_robot(done.stdout):
                return done
            assert time.monotonic() < deadline, f"{command} never showed the lab:\n{done.stdout}"
            time.sleep(0.5)

    def shows_every_robot(self, snapshot: str) -> bool:
        """A row per robot with a pose (x m) and its link up."""
        rows = [re.search(rf"│ {r.id} +│ \d\.\d+ .*│ up ", snapshot) for r in self.lab.lab.robots]
        return all(rows)

    def after(self, command: str) -> None:
        """What the emulator's true world must show after a command of the run."""
        if command.endswith(" start"):
            self.seen.wait_moving(30)
        elif command == "nsblab estop --config lab.yaml":
            sent = time.time()
            wait_until(lambda: first_still(self.seen, sent), 2, "every wheel at 0 after e-stop")

    def stage(self, scene: SimScene) -> None:
        bus = self.lab.bus
        assert bus.wait_queryable(bus.keys.sim_scene, 5.0)
        bus.request(bus.keys.sim_scene, scene, SimScene)

    def place_references(self) -> None:
        """The printed layout on the floor and its blocks, the robots lifted out (section 5)."""
        size = self.lab.lab.robots[0].marker_size_m
        markers = load_reference(self.folder / "sheets" / "references.yaml", default_size=size)
        cards = [RefCard(id=m.id, x=m.x, y=m.y, z=m.z, size=m.size) for m in markers]
        self.stage(SimScene(references=cards, robots_visible=False, by="doc"))

    def charuco_stills(self) -> None:
        """Ten stills of a ChArUco board through the left camera's (pinhole) lens."""
        camera = self.lab.lab.cameras[0]
        f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
        k = np.array([[f, 0, (camera.width - 1) / 2], [0, f, (camera.height - 1) / 2], [0, 0, 1]])
        views = _charuco_views(k, np.zeros(5), (camera.width, camera.height), 10, seed=0)
        for n, view in enumerate(views, start=1):
            cv2.imwrite(str(self.folder / f"board-{n}.png"), view)

    def interrupt_run(self) -> None:
        """Ctrl-C on ``nsblab run``: it must end cleanly with every robot stopped."""
        for process in self.background:
            process.send_signal(signal.SIGINT)
            assert process.wait(30) == 0
        stopped = time.time()
        wait_until(lambda: first_still(self.seen, stopped), 2, "every wheel at 0 after Ctrl-C")

    def close(self) -> None:
        for process in self.background:
            if process.poll() is None:
                process.kill()
                process.wait(10)


@pytest.mark.slow
def test_doc_walkthrough(lab: EmulatedLab) -> None:
    walk = Walkthrough(lab)
    try:
        for step in doc_steps(DOC.read_text(encoding="utf-8")):
            if step.kind == "hw":
                walk.hardware[step.text]()
            else:
                walk.run(step.text)
        walk.interrupt_run()
    finally:
        walk.close()
