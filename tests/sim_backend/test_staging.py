"""Staging the lab's hardware steps on the emulator (``sim/scene``, ``SimFault.reconnect``).

What a person does in a real lab — lay out reference cards, cover a robot's marker, lift the
robots out, cap a lens, unplug a camera or a robot's radio — staged on the virtual cameras and
the emulated links, judged on the frames the cameras deliver and on the robot's replies.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from nsblab.bus.messages import MessageError, RefCard, SimScene, decode
from nsblab.config import load_config
from nsblab.sim_backend.rig import VirtualCameraRig
from nsblab.sim_backend.scene import RefPlacement, Staging
from nsblab.sim_backend.staging import staging_of
from nsblab.sim_backend.world import World
from nsblab.vision.detect import MarkerDetector


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture
def rig(lab):
    return VirtualCameraRig(lab.model_copy(update={"cameras": lab.cameras[:1]}), seed=5)


def shoot(rig: VirtualCameraRig, world: World, staging: Staging) -> np.ndarray | None:
    """The left camera's next frame under ``staging`` (None if it sent nothing)."""
    rig.staging = staging
    world.step(rig.cameras[0].camera.period_s)
    frames = rig.frames(world)
    return frames[0].image if frames else None


def seen_ids(lab, image: np.ndarray) -> set[int]:
    return {d.marker_id for d in MarkerDetector(lab.vision).detect(image)}


def test_clean_staging_shows_every_robot_the_camera_sees(lab, rig):
    world = World(lab)
    ids = seen_ids(lab, shoot(rig, world, Staging()))
    assert ids, "the left camera sees no robot marker in the paper lab's start"
    assert ids <= {r.marker_id for r in lab.robots}


def test_covered_marker_is_not_seen_and_the_others_are(lab, rig):
    world = World(lab)
    before = seen_ids(lab, shoot(rig, world, Staging()))
    covered = next(r for r in lab.robots if r.marker_id in before)
    after = seen_ids(lab, shoot(rig, world, Staging(covered=frozenset({covered.id}))))
    assert after == before - {covered.marker_id}


def test_robots_lifted_out_and_reference_cards_placed(lab, rig):
    world = World(lab)
    cards = (RefPlacement(20, 0.3, 0.4, 0.0, 0.04), RefPlacement(21, 0.5, 0.9, 0.05, 0.04))
    image = shoot(rig, world, Staging(references=cards, robots_visible=False))
    assert seen_ids(lab, image) == {20, 21}


def test_dark_camera_delivers_near_black_frames_and_silent_none(lab, rig):
    world = World(lab)
    dark = shoot(rig, world, Staging(dark=frozenset({"left"})))
    grey = cv2.cvtColor(dark, cv2.COLOR_BGR2GRAY)
    assert grey.mean() < 10 and grey.std() < 3
    assert shoot(rig, world, Staging(silent=frozenset({"left"}))) is None
    assert shoot(rig, world, Staging()) is not None  # a new staging replaces the old


def test_scene_message_round_trips_and_unknown_names_are_refused(lab):
    scene = SimScene(
        references=[RefCard(id=20, x=0.1, y=0.2, z=0.05, size=0.04)],
        covered=[2],
        dark=["left"],
        silent=["right"],
        by="test",
    )
    assert decode(scene.encode(), SimScene) == scene
    staging = staging_of(scene, lab)
    assert staging.references == (RefPlacement(20, 0.1, 0.2, 0.05, 0.04),)
    assert staging.covered == {2} and staging.dark == {"left"} and staging.silent == {"right"}
    assert staging_of(SimScene(), lab) == Staging()
    with pytest.raises(ValueError, match=r"covered: no robot \[9\]"):
        staging_of(SimScene(covered=[9]), lab)
    with pytest.raises(ValueError, match=r"no camera \['top'\]"):
        staging_of(SimScene(dark=["top"]), lab)
    with pytest.raises(MessageError, match="size"):
        decode(b'{"v":1,"kind":"sim_scene","references":[{"id":1,"x":0,"y":0,"z":0,"size":0}]}')


def test_reconnect_ends_a_disconnect_at_once(emulator, serial_link, exchange):
    emu = emulator(robots=1)
    port = serial_link(emu.urls[1], timeout=0.3)
    emu.inject(1, disconnect_for_s=60.0)
    assert exchange(port, b"B\r") == b""
    emu.inject(1, reconnect=True)
    port.reset_input_buffer()
    assert exchange(port, b"B\r").startswith(b"b,")
