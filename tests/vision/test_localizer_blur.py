"""Robots found under blur on realistic frames (the virtual cameras' sensor model: γ 2.2, Bayer,
shot and read noise, JPEG 90; blur in linear light): issue 11, point 3.

1280×960, 20 robots, the paper lab's mounts; found = a robot whose whole card is in a camera's
view, detected there once with every corner within 3 px of the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from nsblab.config.schema import ArucoTuning
from nsblab.vision.detect import MarkerDetector
from tests.support.realcam import lab20, random_world, realistic_cameras, true_corners, whole_cards

SCENES = 4


@pytest.fixture(scope="module")
def lab():
    return lab20()


@pytest.fixture(scope="module")
def worlds(lab):
    return [random_world(lab, seed=k) for k in range(SCENES)]


def found_rate(lab, worlds, sigma: float) -> tuple[float, int, int, list[float]]:
    """(found %, views, wrong ids, corner errors px) at blur σ."""
    detector = MarkerDetector(lab.vision)
    cameras = realistic_cameras(lab, sigma, seed=int(100 * sigma))
    found = views = wrong = 0
    errors: list[float] = []
    for k, world in enumerate(worlds):
        for camera in cameras:
            seen: dict[int, list[np.ndarray]] = {}
            for d in detector.detect(camera.render(world, 0.07 * k)):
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
def test_found_rate_vs_blur(lab, worlds, sigma, goal):
    rate, views, wrong, _ = found_rate(lab, worlds, sigma)
    print(f"σ {sigma} px: {rate:.1f} % of {views} fully visible robot views found, {wrong} wrong")
    assert views >= 100
    assert rate >= goal
    assert wrong == 0


def test_no_accuracy_loss_on_sharp(lab, worlds):
    """At σ 0.4 the blur-robust parameters find every robot, with the corner error of OpenCV's
    default parameters on the same frames."""
    rate, views, wrong, errors = found_rate(lab, worlds, 0.4)
    opencv = lab.model_copy(deep=True)
    opencv.vision.detector = ArucoTuning(group_distance=0.21, cell_margin=0.13, pixels_per_cell=4)
    _, _, _, reference = found_rate(opencv, worlds, 0.4)
    ours = np.median(errors), np.percentile(errors, 99)
    theirs = np.median(reference), np.percentile(reference, 99)
    print(
        f"σ 0.4 px: {rate:.1f} % of {views} found; corner error median / p99 {ours[0]:.2f} / "
        f"{ours[1]:.2f} px (OpenCV's defaults: {theirs[0]:.2f} / {theirs[1]:.2f} px)"
    )
    assert rate == 100.0 and wrong == 0
    assert ours[0] <= theirs[0] + 0.02 and ours[1] <= theirs[1] + 0.05
