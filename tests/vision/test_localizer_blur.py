"""Robots found under blur on realistic frames (γ 2.2, Bayer, noise, JPEG): issue 11, point 3.

1280×960, 20 robots, the paper lab's mounts; found = a robot whose whole card is in a camera's
view, detected there once with every corner within 3 px of the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.vision.detect import MarkerDetector
from tests.support.realcam import (
    Sensor,
    lab20,
    random_world,
    sharp_cameras,
    true_corners,
    whole_cards,
)

SCENES = 4


@pytest.fixture(scope="module")
def lab():
    return lab20()


@pytest.fixture(scope="module")
def scenes(lab):
    cameras = sharp_cameras(lab)
    out = []
    for k in range(SCENES):
        world = random_world(lab, seed=k)
        out.append([(c, world, c.render(world, 0.07 * k)) for c in cameras])
    return out


def found_rate(lab, scenes, sigma: float) -> tuple[float, int, int, list[float]]:
    """(found %, views, wrong ids, corner errors px) at blur σ."""
    detector = MarkerDetector(lab.vision)
    sensor = Sensor(sigma, seed=int(100 * sigma))
    found = views = wrong = 0
    errors: list[float] = []
    for views_of_scene in scenes:
        for camera, world, sharp in views_of_scene:
            seen: dict[int, list[np.ndarray]] = {}
            for d in detector.detect(sensor(sharp)):
                seen.setdefault(d.marker_id, []).append(d.corners)
            truth = true_corners(camera, lab, world)
            wrong += sum(1 for m in seen if m not in truth)
            for marker_id in whole_cards(camera, lab, world):
                views += 1
                if len(seen.get(marker_id, [])) != 1:
                    continue
                e = np.linalg.norm(seen[marker_id][0] - truth[marker_id], axis=1)
                if e.max() < 3.0:
                    found += 1
                    errors.extend(e)
                else:
                    wrong += 1
    return 100.0 * found / views, views, wrong, errors


@pytest.mark.slow
@pytest.mark.parametrize(("sigma", "goal"), [(1.0, 99.0), (1.5, 90.0)])
def test_found_rate_vs_blur(lab, scenes, sigma, goal):
    rate, views, wrong, _ = found_rate(lab, scenes, sigma)
    print(f"σ {sigma} px: {rate:.1f} % of {views} fully visible robot views found, {wrong} wrong")
    assert views >= 100
    assert rate >= goal
    assert wrong == 0


def test_no_accuracy_loss_on_sharp(lab, scenes):
    rate, views, wrong, errors = found_rate(lab, scenes, 0.4)
    median, p99 = np.median(errors), np.percentile(errors, 99)
    print(
        f"σ 0.4 px: {rate:.1f} % of {views} found; corner error median {median:.2f}, "
        f"p99 {p99:.2f} px"
    )
    assert rate == 100.0 and wrong == 0
    assert median <= 0.35 and p99 <= 0.8  # as with OpenCV's default parameters (0.28 / 0.68)
