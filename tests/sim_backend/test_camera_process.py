"""A virtual camera rendering in a process of its own (``sim_backend.camera_process``).

Real child processes (``spawn``) and real pipes: the child renders exactly what the same
renderer renders in this process, reports its failures instead of dying, and never outlives
its parent — closed, or killed with SIGKILL.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.sim_backend.camera_process import CameraProcess, CameraRenderer, Snapshot
from nsblab.sim_backend.scene import Staging
from nsblab.sim_backend.world import World

pytestmark = pytest.mark.slow  # child processes start with a fresh interpreter each


def small_lab():
    lab = load_config("paper")
    camera = lab.cameras[0].model_copy(update={"width": 320, "height": 240})
    return lab.model_copy(update={"cameras": [camera]})


def driving_snapshots(lab, count: int) -> list[Snapshot]:
    world = World(lab)
    world.wheel_speeds[:] = [0.15, 0.12]
    shots = []
    for _ in range(count):
        world.advance_to(world.t + lab.cameras[0].period_s)
        shots.append(Snapshot.of(world))
    return shots


def test_the_child_renders_what_this_process_renders():
    lab = small_lab()
    here = CameraRenderer(lab, 7, "raw", 90)
    there = CameraProcess(lab, 7, "raw", 90)
    try:
        for renderer in (here, there):
            renderer.start(0.0)
        staging = Staging()
        for snapshot in driving_snapshots(lab, 3):
            mine, theirs = here.shoot(snapshot, staging), there.shoot(snapshot, staging)
            assert [f[:3] for f in mine] == [f[:3] for f in theirs]
            assert len(mine) == 1 and mine[0][3] == theirs[0][3]  # the same bytes
    finally:
        there.close()
    assert not _alive(there.pid)


def test_a_rendering_failure_is_reported_and_the_camera_goes_on():
    lab = small_lab()
    camera = CameraProcess(lab, 1, "jpeg", 90)
    try:
        camera.start(0.0)
        good = driving_snapshots(lab, 2)
        first = good[0]
        broken = Snapshot(  # two poses for a team of six
            first.t,
            np.zeros((2, 3)),
            first.wheel_speeds,
            first.target_position,
            first.target_velocity,
        )
        with pytest.raises(RuntimeError, match=f"camera {lab.cameras[0].id}"):
            camera.shoot(broken, Staging())
        frames = camera.shoot(good[1], Staging())
        assert len(frames) == 1 and frames[0][3][:2] == b"\xff\xd8"  # a JPEG
    finally:
        camera.close()


def test_the_child_ends_when_its_parent_is_killed():
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    try:
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(5)
        deadline = time.monotonic() + 5.0
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        parent.kill()


PARENT = """
import time
from tests.sim_backend.test_camera_process import small_lab
from nsblab.sim_backend.camera_process import CameraProcess
camera = CameraProcess(small_lab(), 1, "raw", 90)
print(camera.pid, flush=True)
time.sleep(60)
"""


def _alive(pid: int | None) -> bool:
    """Whether the process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False
