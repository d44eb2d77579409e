"""The camera rig: capture cadence, capture stamps, dropped and late frames."""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.errors import UserError
from nsblab.sim_backend.node import next_capture
from nsblab.sim_backend.rig import VirtualCameraRig
from nsblab.sim_backend.world import World


def small_lab(**realism):
    """The paper lab with 160×120 cameras (fast), synchronised unless realism says otherwise."""
    lab = load_config("paper")
    update = {"width": 160, "height": 120, "capture_offset_s": 0.0, **realism}
    cameras = [c.model_copy(update=update) for c in lab.cameras]
    return lab.model_copy(update={"cameras": cameras})


def run(rig: VirtualCameraRig, world: World, seconds: float, dt: float = 0.01) -> list[tuple]:
    """Step the world, collecting (delivery time, frame)."""
    got = []
    for _ in range(round(seconds / dt)):
        world.step(dt)
        got += [(world.t, f) for f in rig.frames(world)]
    return got


def test_each_camera_captures_once_per_period_with_its_capture_stamp():
    lab = small_lab()
    world = World(lab)
    rig = VirtualCameraRig(lab, seed=1)
    got = run(rig, world, 1.4)
    for camera in lab.cameras:
        frames = [f for _, f in got if f.camera_id == camera.id]
        stamps = np.array([f.stamp for f in frames])
        assert len(frames) == pytest.approx(1.4 / camera.period_s, abs=1)
        np.testing.assert_allclose(np.diff(stamps), camera.period_s, atol=0.0101)
        assert [f.seq for f in frames] == list(range(1, len(frames) + 1))
        assert all(f.image.shape == (120, 160, 3) for f in frames)
    assert all(delivered == f.stamp for delivered, f in got)  # on time


@pytest.mark.slow
def test_frames_are_dropped_at_the_configured_rate():
    lab = small_lab(drop_frame=0.25)
    world = World(lab)
    got = [f for _, f in run(VirtualCameraRig(lab, seed=2), world, 21.0, dt=0.07)]
    dropped = [f for f in got if f.image is None]
    assert len(got) == 600
    assert len(dropped) / len(got) == pytest.approx(0.25, abs=0.07)  # ±4 binomial σ
    assert {f.camera_id for f in dropped} == {"left", "right"}


def test_late_frames_arrive_later_with_their_true_capture_stamp():
    lab = small_lab(late_frame=0.3)
    world = World(lab)
    rig = VirtualCameraRig(lab, seed=3)
    got = run(rig, world, 7.0)
    got += run(rig, world, 0.2)  # let the last late frames arrive
    late = [(t, f) for t, f in got if f.late]
    assert 0.2 < len(late) / len(got) < 0.4
    for delivered, frame in late:
        assert frame.image is not None
        assert 0.5 * 0.07 - 0.011 <= delivered - frame.stamp <= 1.5 * 0.07 + 0.011
    for camera in lab.cameras:  # every capture arrives exactly once
        seqs = sorted(f.seq for _, f in got if f.camera_id == camera.id)
        assert seqs == list(range(1, len(seqs) + 1))


def test_the_image_shows_the_world_at_its_stamp():
    lab = small_lab(noise_std=0.0)
    world = World(lab)
    rig = VirtualCameraRig(lab, seed=4)
    first = rig.frames(world)
    world.poses[:, 0] += 0.05
    world.step(0.07)
    second = rig.frames(world)
    assert [f.stamp for f in first] == [0.0, 0.0] and [f.stamp for f in second] == [0.07, 0.07]
    again = rig.camera("left").render(world, 0.07)
    assert np.array_equal(second[0].image, again)
    assert not np.array_equal(first[0].image, again)


def test_a_lab_without_mounted_cameras_has_no_rig():
    lab = load_config("paper")
    bare = lab.model_copy(
        update={"cameras": [c.model_copy(update={"mount": None}) for c in lab.cameras]}
    )
    with pytest.raises(UserError, match="no camera has a mount"):
        VirtualCameraRig(bare)


def test_capture_offset_shifts_one_camera_grid():
    lab = small_lab()
    lab.cameras[1] = lab.cameras[1].model_copy(update={"capture_offset_s": 0.035})
    world = World(lab)
    got = run(VirtualCameraRig(lab, seed=5), world, 1.0, dt=0.005)
    stamps = {c.id: np.array([f.stamp for _, f in got if f.camera_id == c.id]) for c in lab.cameras}
    n = min(len(stamps["left"]), len(stamps["right"]))
    assert n >= 13
    np.testing.assert_allclose(stamps["right"][:n], stamps["left"][:n] + 0.035, atol=1e-9)
    assert all(delivered == f.stamp for delivered, f in got)  # each at its own capture time


def test_the_emulator_node_wakes_for_each_camera_on_its_offset_grid():
    grids = [(0.07, 0.0), (0.07, 0.035)]
    assert next_capture(10.0, 10.0, grids) == pytest.approx(10.035)
    assert next_capture(10.0, 10.035, grids) == pytest.approx(10.07)
    assert next_capture(10.0, 10.071, grids) == pytest.approx(10.105)
