"""Bad input to the localizer: each case gives a clear warning and never an exception."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab.camera_model import marker_corners
from nsblab.config import load_config
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.localizer import Localizer
from nsblab.vision.sources import FileSource, Frame


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture(scope="module")
def cameras(lab):
    return {c.id: VirtualCamera(c, lab, seed=k) for k, c in enumerate(lab.cameras)}


@pytest.fixture(scope="module")
def calibrations(paper_calibrations):
    return paper_calibrations


@pytest.fixture(scope="module")
def world(lab):
    return World(lab)  # the paper's start: five robots on a row, robot 6 by the target


@pytest.fixture(scope="module")
def views(cameras, world):
    return {cid: cam.render(world) for cid, cam in cameras.items()}


@pytest.fixture
def localizer(lab, calibrations):
    with Localizer(lab, calibrations) as loc:
        yield loc


def _frames(views, stamp=0.0, **replace):
    return [Frame(cid, stamp, replace.get(cid, image)) for cid, image in views.items()]


def _only(warnings, text):
    hits = [w for w in warnings if text in w]
    assert hits, f"no warning with {text!r} in {warnings}"
    return hits


def test_a_black_frame(localizer, views, lab):
    black = np.zeros_like(views["left"])
    poses = localizer.locate(_frames(views, left=black))
    _only(poses.warnings, "camera left: blank frame")
    # the right camera still sees the robots in its half
    assert {r.id for r in poses.robots} >= {3, 4, 5}
    assert all(r.cameras == ["right"] for r in poses.robots)


def test_a_frame_from_one_camera_only(localizer, views):
    poses = localizer.locate([Frame("left", 0.0, views["left"])])
    _only(poses.warnings, "camera right: no frame")
    assert {r.id for r in poses.robots} >= {1, 2, 3}
    assert poses.target is not None


def test_a_missing_camera_and_a_dropped_frame(localizer, views):
    poses = localizer.locate([Frame("left", 0.0, views["left"]), Frame("right", 0.0, None)])
    _only(poses.warnings, "camera right: no image (frame dropped)")
    poses = localizer.locate([Frame("top", 0.0, views["left"]), Frame("left", 0.0, views["left"])])
    _only(poses.warnings, "frame from unknown camera 'top' ignored")
    assert poses.robots


def test_no_frames_at_all(localizer):
    poses = localizer.locate([])
    assert poses.robots == [] and poses.target is None
    assert len(_only(poses.warnings, "no frame")) == 2


def test_a_frame_of_the_wrong_size(localizer, views):
    small = cv2.resize(views["right"], (640, 480))
    poses = localizer.locate(_frames(views, right=small))
    _only(
        poses.warnings, "camera right: image is 640×480 but the camera was calibrated at 1280×960"
    )


def _cover(image: np.ndarray, camera: VirtualCamera, lab, robot_index: int, world) -> np.ndarray:
    """Paint a grey hand over one robot's marker card."""
    robot = lab.robots[robot_index]
    x, y, theta = world.poses[robot_index]
    card = marker_corners(x, y, robot.marker_height_m, theta, 2 * robot.marker_size_m)
    out = image.copy()
    uv = camera.project(card)
    cv2.fillConvexPoly(out, np.round(uv).astype(np.int32), (120, 130, 140))
    return out


def test_a_covered_robot_goes_missing_then_is_found_again(lab, cameras, views, world, localizer):
    limit = lab.vision.missing_after_frames
    covered = {cid: _cover(img, cameras[cid], lab, 2, world) for cid, img in views.items()}
    seen = localizer.locate(_frames(views, 0.0))
    assert seen.robot(3) is not None and seen.missing == []
    for k in range(1, limit + 2):
        poses = localizer.locate(_frames(views, 0.07 * k, **covered))
        assert poses.robot(3) is None
        assert poses.unseen[3] == k
        if k < limit:
            assert 3 not in poses.missing
            assert not [w for w in poses.warnings if "missing" in w]
        elif k == limit:
            assert poses.missing == [3]
            _only(poses.warnings, f"robot 3: missing (unseen for {limit} frame sets)")
        else:
            assert poses.missing == [3]
            assert not [w for w in poses.warnings if "missing" in w]  # said once
    back = localizer.locate(_frames(views, 0.07 * (limit + 2)))
    assert back.robot(3) is not None and back.missing == []
    _only(back.warnings, f"robot 3: found again after {limit + 1} frame sets")


def test_two_robots_with_the_same_marker_id(lab, calibrations, localizer):
    """Robot 2 wears robot 1's marker: marker 1 is ambiguous, neither robot is located."""
    twin = lab.model_copy(deep=True)
    twin.robots[1].marker_id = 1  # the world renders what is worn, bypassing the config check
    world = World(twin)
    frames = [Frame(c.id, 0.0, VirtualCamera(c, twin, seed=2).render(world)) for c in twin.cameras]
    poses = localizer.locate(frames)
    _only(poses.warnings, "marker 1 seen 2 times (two robots wear it?); robot 1 not located")
    ids = {r.id for r in poses.robots}
    assert 1 not in ids and 2 not in ids
    assert {3, 4, 5, 6} <= ids


def test_same_marker_in_each_camera_far_apart(lab, calibrations, localizer):
    """One copy of marker 1 only in the left view, one only in the right view."""
    twin = lab.model_copy(deep=True)
    twin.robots[1].marker_id = 1
    poses = np.array(World(lab).poses)
    poses[0, :2] = (0.08, 0.75)  # only the left camera sees this one
    poses[1, :2] = (1.52, 0.75)  # only the right camera sees this one
    world = World(twin, poses)
    frames = [Frame(c.id, 0.0, VirtualCamera(c, twin, seed=2).render(world)) for c in twin.cameras]
    result = localizer.locate(frames)
    _only(result.warnings, "two markers with one id; robot not located")
    assert result.robot(1) is None


def test_unknown_marker_ids_are_reported_not_used(lab, cameras, calibrations, localizer):
    stranger = lab.model_copy(deep=True)
    stranger.robots[0].marker_id = 17  # not a robot of the lab
    world = World(stranger)
    frames = [
        Frame(c.id, 0.0, VirtualCamera(c, stranger, seed=2).render(world)) for c in stranger.cameras
    ]
    poses = localizer.locate(frames)
    _only(poses.warnings, "unknown marker id(s) [17] ignored")
    assert poses.robot(1) is None and poses.robot(2) is not None


def test_calibration_drift_is_flagged(lab, calibrations, views):
    """The right camera's calibration off by 15 mm: robots in the overlap show the disagreement."""
    shifted = calibrations["right"].projection.copy()
    shift = np.eye(4)
    shift[0, 3] = -0.015  # the camera now believes everything is 15 mm further along +x
    drifted = CameraCalibration("right", (1280, 960), shifted @ shift)
    with Localizer(lab, {"left": calibrations["left"], "right": drifted}) as loc:
        poses = loc.locate(_frames(views))
    hits = _only(poses.warnings, "calibration drift?")
    both = [r for r in poses.robots if len(r.cameras) == 2]
    assert both and all(abs(r.disagreement_m - 0.015) < 0.002 for r in both)
    assert len(hits) == len(both)
    assert all(r.quality < 0.8 for r in both)


def test_a_corrupt_image_file_in_a_replay(tmp_path, lab, localizer, views):
    cv2.imwrite(str(tmp_path / "left-0.png"), views["left"])
    (tmp_path / "left-1.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    source = FileSource("left", str(tmp_path))
    good, bad = source.read(), source.read()
    poses = localizer.locate([good, Frame("right", good.stamp, views["right"])])
    assert poses.warnings == []
    poses = localizer.locate([bad, Frame("right", bad.stamp, views["right"])])
    _only(poses.warnings, "left-1.png: not a readable image")
    assert poses.robots  # the right camera carries on


def test_a_grey_image_and_garbage_arrays(localizer, views):
    grey = cv2.cvtColor(views["left"], cv2.COLOR_BGR2GRAY)
    poses = localizer.locate(_frames(views, left=grey))
    assert poses.warnings == [] and {1, 2, 3} <= {r.id for r in poses.robots}
    poses = localizer.locate(_frames(views, left=views["left"].astype(np.float32)))
    _only(poses.warnings, "not 8-bit")
    poses = localizer.locate(_frames(views, left=np.zeros((960, 1280, 3, 2), np.uint8)))
    _only(poses.warnings, "camera left: not an image (array of shape (960, 1280, 3, 2))")
