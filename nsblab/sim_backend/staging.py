"""A ``sim/scene`` request turned into the virtual cameras' ``Staging``, checked against the lab."""

from __future__ import annotations

from nsblab.bus.messages import SimScene
from nsblab.config.schema import Lab
from nsblab.sim_backend.scene import RefPlacement, Staging


def staging_of(scene: SimScene, lab: Lab) -> Staging:
    """The staging a SimScene asks for; ValueError naming a robot or camera the lab lacks."""
    robots = {r.id for r in lab.robots}
    cameras = {c.id for c in lab.cameras}
    unknown_robots = sorted(set(scene.covered) - robots)
    if unknown_robots:
        raise ValueError(f"sim_scene: covered: no robot {unknown_robots} in lab {lab.lab}")
    unknown_cameras = sorted((set(scene.dark) | set(scene.silent)) - cameras)
    if unknown_cameras:
        raise ValueError(f"sim_scene: dark/silent: no camera {unknown_cameras} in lab {lab.lab}")
    return Staging(
        references=tuple(RefPlacement(c.id, c.x, c.y, c.z, c.size) for c in scene.references),
        covered=frozenset(scene.covered),
        robots_visible=scene.robots_visible,
        dark=frozenset(scene.dark),
        silent=frozenset(scene.silent),
    )
