"""``nsblab demo`` stopped as people stop it — ``kill`` (SIGTERM), closing its terminal (SIGHUP),
Ctrl-C with its output piped into ``tee``, ``kill -9`` — and its errors before anything runs.
Judged on the emulator's true world, heard by a listening peer that gossip meshes with every
node, and on the process table."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from nsblab.bus.address import lookup
from nsblab.bus.session import Bus
from nsblab.config import load_config
from nsblab.system.supervisor import nsblab_command
from tests.support.probe import Observer, Terminal, first_still, lab_processes, wait_until

pytestmark = pytest.mark.slow  # real processes or wall-clock waits


def _demo(run_dir: Path, *extra: str) -> list[str]:
    return nsblab_command("demo", "--out", str(run_dir), "--duration", "60", *extra)


def _observe() -> tuple[Bus, Observer]:
    lab = load_config("paper")
    claim = wait_until(lambda: lookup(lab.lab), 60, "the demo's claim of its lab")
    bus = Bus(lab, "observer", announce=False, connect=[claim.endpoint], listen=["tcp/127.0.0.1:0"])
    return bus, Observer(bus)


def _stopped_cleanly(run_dir: Path, seen: Observer, since: float) -> None:
    last = seen.truth_since(since)[-1]
    assert last.still(seen.ids, seen.ids), f"wheels at exit: {last.wheel_speeds}"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["loop"]["poses_received"] > 0
    assert not lab_processes(str(run_dir))


@pytest.mark.parametrize("how", ["kill", "close the terminal"])
def test_a_stopped_demo_stops_every_robot_and_still_writes_its_summary(
    tmp_path: Path, how: str
) -> None:
    run_dir = tmp_path / "run"
    terminal = Terminal(_demo(run_dir))
    bus, seen = _observe()
    try:
        seen.wait_moving(60)
        assert "nsblab estop --config paper" in terminal.text  # it told us how to stop it
        stopping = time.time()
        if how == "kill":
            terminal.process.send_signal(signal.SIGTERM)
        else:
            terminal.close()
        assert terminal.process.wait(30) in (0, 1)  # 1: stopped before the mission was done
        _stopped_cleanly(run_dir, seen, stopping)
    finally:
        if terminal.process.poll() is None:
            terminal.process.kill()
        bus.close()


def test_ctrl_c_on_a_demo_piped_into_tee_still_writes_its_summary(tmp_path: Path) -> None:
    """Ctrl-C on ``nsblab demo | tee demo.log`` ends tee too, so the demo's last lines meet a
    pipe nobody reads: it still stops every robot and writes its summary."""
    run_dir = tmp_path / "run"
    demo = subprocess.Popen(_demo(run_dir), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    bus, seen = _observe()
    try:
        seen.wait_moving(60)
        demo.stdout.close()  # tee is gone
        demo.stderr.close()
        stopping = time.time()
        demo.send_signal(signal.SIGINT)
        assert demo.wait(30) in (0, 1)
        _stopped_cleanly(run_dir, seen, stopping)
    finally:
        if demo.poll() is None:
            demo.kill()
        bus.close()


def test_a_demo_killed_with_sigkill_leaves_no_robot_moving_and_no_process(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    demo = subprocess.Popen(_demo(run_dir), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus, seen = _observe()
    try:
        seen.wait_moving(60)
        killed_at = time.time()
        demo.kill()
        demo.wait(5)
        wait_until(lambda: not lab_processes(str(run_dir)), 1.5, "every orphaned node to exit")
        still = first_still(seen, killed_at)
        assert still is not None and still.stamp - killed_at < 1.0
        assert seen.truth_since(killed_at)[-1].still(seen.ids, seen.ids)
    finally:
        if demo.poll() is None:
            demo.kill()
        for pid in lab_processes(str(run_dir)):
            os.kill(pid, signal.SIGKILL)
        bus.close()


def test_a_broken_camera_source_is_reported_within_seconds(tmp_path: Path) -> None:
    from nsblab.config import resolve_config_path

    text = resolve_config_path("paper").read_text(encoding="utf-8")
    broken = tmp_path / "broken.yaml"
    broken.write_text(text.replace("source: sim://left", "source: /dev/video-missing"))
    started = time.monotonic()
    result = subprocess.run(
        nsblab_command("demo", "--config", str(broken), "--out", str(tmp_path / "run")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "cannot open source '/dev/video-missing'" in result.stderr
    assert "node vision failed" in result.stderr
    assert time.monotonic() - started < 30  # was: "did not come up in 60 s"
    assert not lab_processes(str(tmp_path / "run"))


@pytest.mark.parametrize("option", ["--out", "--record"])
def test_an_unwritable_output_is_one_line_before_any_node_starts(
    tmp_path: Path, option: str
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    place = str(blocker / "inside")  # a path under a file cannot be made
    args = ["--out", place] if option == "--out" else ["--out", str(tmp_path / "run")]
    if option == "--record":
        args += ["--record", str(blocker / "run.mcap")]
    result = subprocess.run(
        nsblab_command("demo", *args), capture_output=True, text=True, timeout=30
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0], result.stderr
    assert not (tmp_path / "run" / "nodes.log").exists()


@pytest.mark.parametrize("robots", ["9", "a,b"])
def test_a_driver_for_unknown_robots_is_a_one_line_error(robots: str) -> None:
    result = subprocess.run(
        nsblab_command("node", "driver", "--robots", robots), capture_output=True, text=True
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--robots" in lines[0], result.stderr


def test_a_node_with_a_configuration_error_stops_the_daemon_with_its_line(tmp_path: Path) -> None:
    from nsblab.config import resolve_config_path

    text = resolve_config_path("paper").read_text(encoding="utf-8")
    broken = tmp_path / "broken.yaml"
    broken.write_text(text.replace("source: sim://left", "source: /dev/video-missing"))
    result = subprocess.run(
        nsblab_command("run", "--config", str(broken), "--nodes", "vision"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    last = result.stderr.strip().splitlines()[-1]
    assert "node vision failed" in last and "/dev/video-missing" in last  # and not restarted
