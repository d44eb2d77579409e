"""The emulated lab's virtual-camera fit is kept in the user's cache: a lab that starts again
takes the fit it made before, exactly; any change to what the fit depends on refits."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from nsblab.config import Lab, load_config
from nsblab.system import virtual
from nsblab.system.virtual import cache_dir, cached_calibration, fit_key

pytestmark = pytest.mark.slow  # each fit renders and fits both cameras (≈ 2 s of CPU)


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(virtual.ENV_CACHE_DIR, str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def lab() -> Lab:
    return load_config("paper")


def fields(calibration) -> dict:
    data = dataclasses.asdict(calibration)
    data.pop("_plane_cache")
    return data


def test_a_second_start_takes_the_first_fit_exactly(
    cache: Path, lab: Lab, monkeypatch: pytest.MonkeyPatch
) -> None:
    fitted = cached_calibration(lab)
    assert cache_dir() == cache and len(list(cache.glob("virtual-calibration-*.json"))) == 1

    def refit(_lab: Lab) -> None:
        raise AssertionError("refitted a setup the cache holds")

    monkeypatch.setattr(virtual, "calibrate_virtual", refit)
    again = cached_calibration(lab)
    assert set(again) == set(fitted) == {c.id for c in lab.cameras}
    for camera_id, calibration in fitted.items():
        first, second = fields(calibration), fields(again[camera_id])
        np.testing.assert_array_equal(first.pop("projection"), second.pop("projection"))
        assert first == second
        assert (
            again[camera_id].plane_to_image(0.05).tolist()
            == calibration.plane_to_image(0.05).tolist()
        )


def test_what_the_fit_depends_on_changes_the_key(lab: Lab) -> None:
    camera = lab.cameras[0].model_copy(update={"blur_px": 1.2})
    blurred = lab.model_copy(update={"cameras": [camera, *lab.cameras[1:]]})
    robot = lab.robots[0].model_copy(update={"marker_size_m": 0.05})
    bigger = lab.model_copy(update={"robots": [robot, *lab.robots[1:]]})
    keys = {fit_key(lab), fit_key(blurred), fit_key(bigger)}
    assert len(keys) == 3
    assert fit_key(load_config("paper")) == fit_key(lab)  # the same setup, read again


def test_a_corrupt_cache_is_refitted_and_rewritten_whole(cache: Path, lab: Lab) -> None:
    cache.mkdir()
    entry = cache / f"virtual-calibration-{fit_key(lab)}.json"
    entry.write_text('{"left": {"camera_id": ')  # cut off mid-write
    fitted = cached_calibration(lab)
    assert set(fitted) == {c.id for c in lab.cameras}
    assert entry.read_text().startswith('{"left": {"camera_id": "left"')  # rewritten whole


def test_an_unwritable_cache_only_costs_the_fit(
    tmp_path: Path, lab: Lab, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv(virtual.ENV_CACHE_DIR, str(tmp_path / "a-file" / "cache"))  # root too
    assert set(cached_calibration(lab)) == {c.id for c in lab.cameras}
