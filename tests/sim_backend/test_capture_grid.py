"""The emulator node's cameras keep their capture grid when rendering falls behind.

A real EmulatorNode publishes its frames on a real Zenoh session (loopback); the test hears them
on the bus. Rendering is slowed by sleeping in the rig's ``frames``, standing in for a busy
machine (so the cameras render in the node's process here: ``camera_processes=False``). The
capture instants must stay on ``start + k·T`` and none may be skipped while the render queue has
room; with the queue too short for the slowness, lost instants are counted.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import numpy as np
import pytest

from nsblab.bus.messages import CameraFrame
from nsblab.bus.session import Bus
from nsblab.config import load_config
from nsblab.sim_backend import node as emulator_node
from nsblab.sim_backend.node import EmulatorNode
from nsblab.sim_backend.rig import VirtualCameraRig

pytestmark = pytest.mark.slow  # a Zenoh session and wall-clock seconds

RUN_S = 1.6


OFFSETS_S = [0.0, 0.035]  # the right camera synchronised with the left, or half a period late


def small_isolated_lab(offset_s: float):
    """The paper lab with 160×120 cameras (the right one ``offset_s`` behind), on a loopback
    port of its own."""
    lab = load_config("paper")
    cameras = [
        c.model_copy(update={"width": 160, "height": 120, "capture_offset_s": k * offset_s})
        for k, c in enumerate(lab.cameras)
    ]
    zenoh = lab.zenoh.model_copy(update={"listen": ["tcp/127.0.0.1:0"], "connect": []})
    return lab.model_copy(update={"cameras": cameras, "zenoh": zenoh, "lab": "capture-grid"})


def slowed(monkeypatch, every: int, periods: float) -> None:
    """Each rig's every ``every``-th frame set takes ``periods`` camera periods longer."""
    original = VirtualCameraRig.frames
    calls: dict[int, int] = defaultdict(int)

    def frames(self, world):
        calls[id(self)] += 1
        if calls[id(self)] % every == 0:
            time.sleep(periods * self.cameras[0].camera.period_s)
        return original(self, world)

    monkeypatch.setattr(VirtualCameraRig, "frames", frames)


def run_cameras(lab) -> tuple[dict[str, list[float]], int]:
    """The capture stamps heard per camera during RUN_S, and the node's lost instants."""
    stamps: dict[str, list[float]] = defaultdict(list)
    with Bus(lab, "emulator") as bus:
        node = EmulatorNode(lab, bus, seed=1, frame_encoding="raw", camera_processes=False)
        bus.subscribe(
            bus.keys.camera_all, CameraFrame, lambda f, _key: stamps[f.camera].append(f.stamp)
        )
        node.start()
        stop = threading.Event()
        runner = threading.Thread(target=node.run, args=(stop,))
        runner.start()
        time.sleep(RUN_S)
        stop.set()
        runner.join(5.0)
        node.stop()
        return stamps, node.stats()["frames_skipped"]


def grid_steps(stamps: list[float], period_s: float) -> np.ndarray:
    """Δstamp in periods: 1 everywhere when no instant is skipped."""
    return np.diff(np.asarray(stamps)) / period_s


@pytest.mark.parametrize("offset_s", OFFSETS_S)
def test_capture_instants_stay_on_the_grid_when_rendering_is_slow(monkeypatch, offset_s):
    lab = small_isolated_lab(offset_s)
    slowed(monkeypatch, every=4, periods=1.5)  # the old loop lost an instant at each of these
    stamps, skipped = run_cameras(lab)
    assert skipped == 0
    for camera in lab.cameras:
        steps = grid_steps(stamps[camera.id], camera.period_s)
        assert len(steps) >= RUN_S / camera.period_s - 4
        np.testing.assert_allclose(steps, 1.0, atol=0.15)


@pytest.mark.parametrize("offset_s", OFFSETS_S)
def test_instants_lost_to_a_full_queue_are_counted(monkeypatch, offset_s):
    lab = small_isolated_lab(offset_s)
    monkeypatch.setattr(emulator_node, "CAPTURE_QUEUE", 1)
    slowed(monkeypatch, every=1, periods=1.5)  # sustained overload: the queue cannot absorb it
    stamps, skipped = run_cameras(lab)
    assert skipped > 0
    first = min(s[0] for s in stamps.values())
    for camera in lab.cameras:
        steps = grid_steps(stamps[camera.id], camera.period_s)
        np.testing.assert_allclose(steps, np.round(steps), atol=0.15)  # still on the grid
        assert steps.max() >= 2
        phase = (np.asarray(stamps[camera.id]) - first - camera.capture_offset_s) / camera.period_s
        np.testing.assert_allclose(phase, np.round(phase), atol=0.15)  # on its own grid


def test_a_capture_instant_is_on_the_grids_that_hold_it() -> None:
    grids = [(0.07, 0.0), (0.07, 0.035)]
    assert emulator_node.on_grid(10.0, 10.0 + 0.07, grids) == [0]
    assert emulator_node.on_grid(10.0, 10.0 + 0.035 + 2 * 0.07, grids) == [1]
    assert emulator_node.on_grid(10.0, 10.02, grids) == []
    assert emulator_node.on_grid(10.0, 10.0 + 0.07, [(0.07, 0.0), (0.07, 0.0)]) == [0, 1]


def test_capture_instants_cover_every_camera_s_offset_grid() -> None:
    grids = [(0.07, 0.0), (0.07, 0.035)]  # the second camera 35 ms behind the first
    instants, after = [], -1.0
    for _ in range(6):
        after = emulator_node.next_capture(10.0, after if instants else 9.99, grids)
        instants.append(round(after - 10.0, 6))
    assert instants == [0.0, 0.035, 0.07, 0.105, 0.14, 0.175]
