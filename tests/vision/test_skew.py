"""Cameras that are not synchronised: the right camera captures 35 ms after the left while the
robots drive at 15 cm/s (issue 11, point 5). The virtual-camera rig captures from a world stepped
at 5 ms (the paper lab's sensor: 16 ms exposure, so moving markers smear); the frames are paired
by capture stamp and located.

A frame's light is collected over [stamp − exposure, stamp], so a moving robot appears where it
was at mid-exposure: the truth is taken there, at t* − exposure / 2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.sim_backend.rig import VirtualCameraRig
from nsblab.sim_backend.world import World
from nsblab.vision.localizer import Localizer
from nsblab.vision.node import StatusWindow
from nsblab.vision.pairing import FramePairer
from nsblab.vision.sources import Frame

SKEW_S = 0.035
STEP_S = 0.005
SETS = 6
# Four robots in the band both cameras see (x ≈ 0.8 m), two outside it; headings along and
# across the band, all driving straight.
POSES = [
    (0.78, 0.35, math.pi / 2),
    (0.82, 0.62, math.pi / 2 + 0.3),
    (0.80, 0.90, -math.pi / 2),
    (0.79, 1.18, -math.pi / 2 - 0.2),
    (0.30, 0.40, 0.0),
    (1.30, 1.10, math.pi),
]
OVERLAP = [1, 2, 3, 4]  # robot ids in the band


@pytest.fixture(scope="module")
def lab():
    lab = load_config("paper")
    lab.cameras[1].capture_offset_s = SKEW_S
    return lab


@pytest.fixture(scope="module")
def calibrations(paper_calibrations):
    return paper_calibrations


def drive(lab, speed_m_s: float = 0.15) -> tuple[list[list[Frame]], list[np.ndarray]]:
    """SETS frame sets from the rig, and the true poses at each set's mid-exposure of the later
    capture (from a second world: constant wheel speeds integrate exactly to any instant)."""
    world, truth_world = World(lab, np.array(POSES)), World(lab, np.array(POSES))
    for w in (world, truth_world):
        for i in range(len(POSES)):
            w.set_wheel_speeds(i, speed_m_s, speed_m_s)
    rig = VirtualCameraRig(lab, seed=40)
    pairer = FramePairer([c.id for c in lab.cameras], 0.040, max_wait_s=10.0)
    end = (SETS - 1) * lab.period_s + SKEW_S
    while True:
        for frame in rig.frames(world):
            pairer.add(Frame(frame.camera_id, frame.stamp, frame.image), now=world.t)
        if world.t >= end - 1e-9:
            break
        world.step(STEP_S)
    sets = []
    while (frames := pairer.pop(now=1e9)) is not None:
        sets.append(frames)
    truth = []
    for k in range(SETS):
        truth_world.advance_to(k * lab.period_s + SKEW_S - lab.cameras[1].sensor.exposure_s / 2)
        truth.append(truth_world.poses.copy())
    return sets, truth


@pytest.fixture(scope="module")
def located(lab, calibrations):
    sets, truth = drive(lab)
    assert len(sets) == SETS
    with Localizer(lab, calibrations) as localizer:
        return [localizer.locate(frames) for frames in sets], truth


def test_stamp_is_the_later_capture(lab, located):
    results, _ = located
    for k, result in enumerate(results):
        assert result.stamp == pytest.approx(k * lab.period_s + SKEW_S, abs=1e-9)
        assert result.skew_s == pytest.approx(SKEW_S, abs=1e-9)
        assert result.offsets_s["left"] == pytest.approx(-SKEW_S, abs=1e-9)
        assert result.offsets_s["right"] == 0.0


def test_fused_overlap_agrees_within_1mm_with_35ms_skew(lab, located):
    results, truth = located
    first = [results[0].robot(i).disagreement_m for i in OVERLAP]
    print(
        "uncompensated (first set, no velocity yet): disagreement mm",
        np.round(1e3 * np.array(first), 2),
    )
    assert min(first) > 0.004  # 15 cm/s × 35 ms ≈ 5 mm
    assert not any("disagree" in w for w in results[0].warnings)  # not taken for drift
    gaps, errors = [], []
    for result, poses in zip(results[2:], truth[2:], strict=True):
        for robot_id in OVERLAP:
            pose = result.robot(robot_id)
            assert pose is not None and len(pose.cameras) == 2
            x, y, _ = poses[robot_id - 1]
            gaps.append(pose.disagreement_m)
            errors.append(math.hypot(pose.x - x, pose.y - y))
    gaps, errors = 1e3 * np.array(gaps), 1e3 * np.array(errors)
    print(
        f"compensated: disagreement max {gaps.max():.2f} mm, error at t* max {errors.max():.2f} mm"
    )
    assert gaps.max() <= 1.0
    assert errors.max() <= 1.0


def test_skew_is_in_vision_status(lab, located):
    results, _ = located
    window = StatusWindow(
        [c.id for c in lab.cameras], ["camera left: kept with --force"], {"left": 0.61}
    )
    for result in results:
        window.add([], result, 0.01)
    status = window.status()
    assert status.skew_ms == pytest.approx(1e3 * SKEW_S, abs=1e-6)
    offsets = {c.camera: c.offset_ms for c in status.cameras}
    assert offsets == pytest.approx({"left": -1e3 * SKEW_S, "right": 0.0}, abs=1e-6)
    assert status.calibration_warnings == ["camera left: kept with --force"]
    assert [c.edge_bias_px for c in status.cameras] == [0.61, 0.0]
