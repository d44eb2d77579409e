"""Labs of any team size and random formations for the controller tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from nsblab.config import Lab, load_config


def team_lab(size: int, robot: dict | None = None, controller: dict | None = None) -> Lab:
    """The paper's lab with ``size`` identical robots (ids 1…size) and optional overrides."""
    base = load_config("paper")
    data = base.model_dump()
    template = {**base.robots[0].model_dump(), "start": None, **(robot or {})}
    data["robots"] = [
        {**template, "id": i + 1, "marker_id": i + 1, "link": f"socket://127.0.0.1:{9000 + i}"}
        for i in range(size)
    ]
    if controller:
        data["controller"] = {**data["controller"], **controller}
    return Lab.model_validate(data)


def random_formation(rng: np.random.Generator, size: int, spread: float = 0.5) -> np.ndarray:
    """Poses (size, 3) scattered around (0.8, 0.75) with random headings."""
    xy = np.array([0.8, 0.75]) + rng.uniform(-spread, spread, (size, 2))
    return np.column_stack((xy, rng.uniform(-np.pi, np.pi, size)))


@pytest.fixture(scope="session")
def make_lab() -> Callable[..., Lab]:
    """team_lab(size, robot=None, controller=None) -> Lab, cached (treat the labs as read-only)."""
    cache: dict[str, Lab] = {}

    def make(size: int, robot: dict | None = None, controller: dict | None = None) -> Lab:
        key = repr((size, sorted((robot or {}).items()), sorted((controller or {}).items())))
        if key not in cache:
            cache[key] = team_lab(size, robot, controller)
        return cache[key]

    return make


@pytest.fixture(scope="session")
def make_formation() -> Callable[..., np.ndarray]:
    """random_formation(rng, size, spread=0.5) -> poses (size, 3)."""
    return random_formation
