"""The localizer's tracking on the virtual cameras' frames, as the bus carries them.

Each frame set is the paper lab's two cameras rendering the world (sensor model, σ 0.9 blur),
encoded as JPEG with restart markers (``nsblab.jpeg_tiles``: what the localizer reads windows
of). Robots and the target are tracked in windows; these tests make them enter, leave, hide
and jump, and check that every one is found where it is, in the set it can first be seen.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nsblab.config import load_config
from nsblab.config.schema import Lab
from nsblab.jpeg_tiles import restart_interval
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.scene import Staging
from nsblab.sim_backend.world import World, random_start_poses
from nsblab.system.virtual import calibrate_virtual
from nsblab.vision.frames import JpegFrame
from nsblab.vision.localizer import Localization, Localizer
from nsblab.vision.sources import Frame
from tests.support.realcam import whole_cards

TOLERANCE_M = 0.003  # a robot or the target found where it is
OUT_OF_VIEW = (-0.6, -0.6)  # off the floor, in no camera's view


@pytest.fixture(scope="module")
def lab() -> Lab:
    return load_config("paper")


@pytest.fixture(scope="module")
def calibrations(lab):
    return calibrate_virtual(lab, seed=5)


class Run:
    """A world, its cameras and one localizer: ``shoot`` renders a set and locates it."""

    def __init__(self, lab: Lab, calibrations, seed: int, speed_m_s: float = 0.05) -> None:
        self.lab = lab
        self.world = World(lab, random_start_poses(lab, seed=seed, margin_m=0.15))
        self.world.target.position = self._clear_spot(seed)
        for i in range(len(lab.robots)):
            self.world.set_wheel_speeds(i, speed_m_s, speed_m_s * 1.1)
        self.cameras = [VirtualCamera(c, lab, seed=seed + k) for k, c in enumerate(lab.cameras)]
        self.localizer = Localizer(lab, calibrations)
        self.staging = Staging()
        self.sets = 0

    def _clear_spot(self, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        clearance = self.lab.target.radius_m + self.lab.robots[0].body_radius_m + 0.02
        while True:
            p = rng.uniform(
                [0.2, 0.2], [self.lab.arena.width_m - 0.2, self.lab.arena.height_m - 0.2]
            )
            if np.min(np.hypot(*(self.world.poses[:, :2] - p).T)) > clearance:
                return p

    def shoot(self) -> Localization:
        t = self.sets * self.lab.period_s
        self.world.advance_to(t)
        frames = [Frame(c.camera.id, t, JpegFrame(self._jpeg(c, t))) for c in self.cameras]
        self.sets += 1
        return self.localizer.locate(frames)

    def _jpeg(self, camera: VirtualCamera, t: float) -> bytes:
        image = camera.render(self.world, t, compress=False, staging=self.staging)
        params = [cv2.IMWRITE_JPEG_QUALITY, camera.camera.sensor.jpeg_quality]
        params += [cv2.IMWRITE_JPEG_RST_INTERVAL, restart_interval(image.shape[1])]
        ok, data = cv2.imencode(".jpg", image, params)
        assert ok
        return data.tobytes()

    def error_m(self, located: Localization, index: int) -> float:
        """How far robot ``index`` was located from where it is (m); inf if not located."""
        pose = located.robot(self.lab.robots[index].id)
        if pose is None:
            return math.inf
        return math.hypot(pose.x - self.world.poses[index, 0], pose.y - self.world.poses[index, 1])

    def target_error_m(self, located: Localization) -> float:
        if located.target is None:
            return math.inf
        x, y = self.world.target.position
        return math.hypot(located.target.x - x, located.target.y - y)

    def in_view(self, index: int) -> bool:
        marker_id = self.lab.robots[index].marker_id
        return any(marker_id in whole_cards(c, self.lab, self.world) for c in self.cameras)

    def all_found(self, located: Localization, but: int | None = None) -> bool:
        """Whether every robot (but one) was located where it is."""
        errors = [self.error_m(located, i) for i in range(len(self.lab.robots)) if i != but]
        return all(e < TOLERANCE_M for e in errors) or pytest.fail(
            f"set {self.sets - 1}: errors {errors} m, warnings {located.warnings}"
        )


@pytest.fixture
def run(lab, calibrations):
    runs: list[Run] = []

    def make(seed: int, speed_m_s: float = 0.05) -> Run:
        runs.append(Run(lab, calibrations, seed, speed_m_s))
        return runs[-1]

    yield make
    for r in runs:
        r.localizer.close()


def test_a_driving_team_is_tracked_in_windows_with_a_periodic_full_search(lab, run):
    r = run(seed=1)
    sets = []
    for _ in range(18):
        sets.append(r.shoot())
        assert r.all_found(sets[-1])
        assert r.target_error_m(sets[-1]) < TOLERANCE_M
    whole = [k for k, s in enumerate(sets) if s.whole_frames]
    due = math.ceil(lab.vision.full_search_period_s / lab.period_s)  # the first set is whole
    assert whole == [0, due], whole


def test_an_occluded_robot_is_searched_for_at_once_and_found_when_uncovered(run):
    r = run(seed=2)
    for _ in range(3):
        assert r.all_found(r.shoot())
    r.staging = Staging(covered=frozenset({r.lab.robots[0].id}))
    for _ in range(3):
        hidden = r.shoot()
        assert hidden.robot(r.lab.robots[0].id) is None
        assert r.all_found(hidden, but=0)
        assert sorted(hidden.whole_frames) == sorted(c.id for c in r.lab.cameras)
    r.staging = Staging()
    back = r.shoot()
    assert r.all_found(back)
    assert not r.shoot().whole_frames  # tracked in windows again


def test_a_kidnapped_robot_is_found_at_its_new_place_in_the_same_set(run):
    r = run(seed=3)
    for _ in range(3):
        assert r.all_found(r.shoot())
    x, y, theta = r.world.poses[0]
    r.world.poses[0] = (r.lab.arena.width_m - x, r.lab.arena.height_m - y, theta + 2.0)
    assert math.hypot(r.world.poses[0, 0] - x, r.world.poses[0, 1] - y) > 0.3
    assert r.in_view(0)
    jumped = r.shoot()
    assert r.all_found(jumped)
    assert jumped.whole_frames
    r.shoot()
    assert not r.shoot().whole_frames


def test_a_robot_leaving_the_view_goes_missing_and_is_found_when_it_enters_again(lab, run):
    r = run(seed=4)
    for _ in range(2):
        assert r.all_found(r.shoot())
    back_at = r.world.poses[0].copy()
    r.world.poses[0, :2] = OUT_OF_VIEW
    r.world.set_wheel_speeds(0, 0.0, 0.0)
    assert not r.in_view(0)
    gone = []
    for _ in range(lab.vision.missing_after_frames):
        gone.append(r.shoot())
        assert r.all_found(gone[-1], but=0) and gone[-1].robot(lab.robots[0].id) is None
    assert all(s.whole_frames for s in gone)  # a robot missing: searched for in every set
    assert lab.robots[0].id in gone[-1].missing
    r.world.poses[0] = back_at
    entered = r.shoot()
    assert r.all_found(entered)
    assert lab.robots[0].id not in entered.missing


def test_a_robot_gone_from_view_is_searched_for_in_the_frames_border_strips_only(lab, run):
    r = run(seed=4)
    for _ in range(2):
        assert r.all_found(r.shoot())
    r.world.poses[0, :2] = OUT_OF_VIEW
    r.world.set_wheel_speeds(0, 0.0, 0.0)
    sets = []
    for _ in range(9):  # its track expires after 5 sets (max_gap_s)
        sets.append(r.shoot())
        assert r.all_found(sets[-1], but=0)
    cameras = sorted(c.id for c in lab.cameras)
    assert all(s.whole_frames for s in sets[: lab.vision.missing_after_frames])
    assert all(sorted(s.border_frames) == cameras and not s.whole_frames for s in sets[-3:])


def test_a_robot_driving_into_the_view_is_found_once_its_card_is_whole(lab, run):
    r = run(seed=6, speed_m_s=0.0)
    for _ in range(2):
        r.shoot()
    # from beside the floor's left edge, straight into it at 15 cm/s
    y = r.world.poses[0, 1]
    r.world.poses[0] = (-0.12, y, 0.0)
    r.world.set_wheel_speeds(0, 0.15, 0.15)
    entered = None
    for _ in range(12):
        located = r.shoot()
        assert r.all_found(located, but=0)
        if r.in_view(0):
            entered = located
            break
    assert entered is not None, "the robot never came into view"
    assert r.error_m(entered, 0) < TOLERANCE_M


def test_the_target_lost_and_found_again_and_jumping_while_tracked(lab, run):
    r = run(seed=7)
    for _ in range(3):
        assert r.target_error_m(r.shoot()) < TOLERANCE_M
    elsewhere = r.world.target.position.copy()
    r.world.target.position = np.array(OUT_OF_VIEW)
    for _ in range(2):
        gone = r.shoot()
        assert gone.target is None
        assert r.all_found(gone)
    r.world.target.position = elsewhere
    assert r.target_error_m(r.shoot()) < TOLERANCE_M
    assert r.target_error_m(r.shoot()) < TOLERANCE_M
    # a jump across the floor while tracked in windows: found there in the same set
    before = r.world.target.position.copy()
    r.world.target.position = r._clear_spot(seed=70)
    assert np.hypot(*(r.world.target.position - before)) > 0.2
    assert r.target_error_m(r.shoot()) < TOLERANCE_M
