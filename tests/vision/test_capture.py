"""``nsblab capture``: stills from the configured source, their stamp and rate, and why not.

The live tests run ``nsblab capture`` as a process against an emulated lab whose emulator node
publishes the virtual cameras on ``sim/camera/*`` (run them under the shared lock), and stage a
capped or unplugged camera with ``sim/scene``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from PIL import Image

from nsblab.bus.messages import RefCard, SimScene
from nsblab.cli import main
from nsblab.config import load_config, resolve_config_path
from nsblab.config.schema import Camera, CaptureSettings
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.world import World
from nsblab.system.lab import EmulatedLab
from nsblab.vision.capture import (
    CaptureReport,
    apply_settings,
    mean_image,
    read_stamp,
    watch,
    write_still,
)
from nsblab.vision.detect import MarkerDetector
from nsblab.vision.fitting import calibrate_image
from nsblab.vision.markers import arena_layout
from nsblab.vision.sources import Frame, SimSource

pytestmark = pytest.mark.slow  # real processes, image sheets or wall-clock waits


def nsblab(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "nsblab", *args], capture_output=True, text=True, timeout=timeout
    )


# --- in process -------------------------------------------------------------------------------


def small_camera(noise_std: float) -> Camera:
    """A 320×240 virtual camera on the paper mount, with today's display-space noise model."""
    mount = load_config("paper").cameras[0].mount
    return Camera(
        id="left", source="sim://left", width=320, height=240, mount=mount, noise_std=noise_std
    )


def test_capture_mean_of_n_frames_beats_noise():
    lab = load_config("paper")
    world = World(lab)
    noisy = VirtualCamera(small_camera(2.0), lab, seed=4)
    clean = VirtualCamera(small_camera(0.0), lab, seed=4).render(world, 0.0).astype(float)
    clock = iter(np.arange(100) * 0.07)

    def shoot() -> Frame:
        t = next(clock)
        return Frame("left", t, noisy.render(world, t))

    single_std = np.std(noisy.render(world, 9.0) - clean)
    for n in (4, 16):
        frames, report = watch(SimSource("left", provider=shoot), n, keep=n)
        assert report.frames == n and report.averaged == n
        assert report.fps == pytest.approx(1 / 0.07)
        residual = np.std(mean_image(frames) - clean)
        # σ/√N, with the rounding of the mean (variance 1/12) on top.
        expected = np.sqrt(single_std**2 / n + 1 / 12)
        assert residual == pytest.approx(expected, rel=0.3), n


def test_png_carries_stamp_and_it_reads_back(tmp_path):
    image = np.zeros((8, 12, 3), np.uint8)
    image[..., 2] = 200  # red, in BGR: the PNG must not swap the channels
    report = CaptureReport("left", 5, 0, (12, 8), 1781000000.25, 14.3, 0.08, 60.0, 3.0, {}, 5)
    path = tmp_path / "left.png"
    write_still(path, image, report)
    stamp = read_stamp(path)
    assert stamp == "2026-06-09T10:13:20.250000+00:00 (1781000000.250000)"
    with Image.open(path) as png:
        assert png.info["nsblab:camera"] == "left" and png.info["nsblab:frames"] == "5"
        assert png.info["nsblab:fps"] == "14.300"
        assert np.asarray(png)[0, 0].tolist() == [200, 0, 0]
    assert read_stamp(tmp_path / "missing.png") is None


class FakeCapture:
    """A camera driver that takes the exposure and the format and ignores focus."""

    def __init__(self) -> None:
        self.values: dict[int, float] = {}

    def set(self, prop: int, value: float) -> bool:
        if prop != cv2.CAP_PROP_FOCUS:
            self.values[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.values.get(prop, 0.0)


def test_settings_readback_reported():
    settings = CaptureSettings(fourcc="MJPG", auto_exposure=False, exposure=150, focus=20)
    report = apply_settings(FakeCapture(), settings, 1280, 960)
    assert report == {
        "fourcc": "asked MJPG, reads MJPG",
        "auto_exposure": "asked off, reads 1",
        "exposure": "asked 150, reads 150",
        "focus": "not supported by this camera (reads 0)",
    }


def lab_with_left_source(folder: Path, source: str) -> Path:
    data = yaml.safe_load(resolve_config_path("paper").read_text(encoding="utf-8"))
    data["cameras"][0]["source"] = source
    path = folder / "lab.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def capture_error(capsys, config: Path, out: Path, *more: str) -> str:
    argv = ["capture", "--config", str(config), "--camera", "left", "--out", str(out), *more]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert not out.exists()
    return err


def test_capture_from_a_replayed_folder_ends_with_the_folder(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, grey in enumerate((90, 100, 110)):
        cv2.imwrite(str(folder / f"f{k}.png"), np.full((48, 64, 3), grey, np.uint8))
    config = lab_with_left_source(tmp_path, f"file://{folder}?period=0.1")
    out = tmp_path / "left.png"
    started = time.monotonic()
    argv = ["capture", "--config", str(config), "--camera", "left", "--out", str(out)]
    assert main([*argv, "--frames", "3", "--json"]) == 0
    assert time.monotonic() - started < 4  # not the 5 s timeout: the replay ended
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 3 and report["averaged"] == 3 and report["size"] == [64, 48]
    assert report["fps"] == pytest.approx(10.0)
    assert np.asarray(Image.open(out))[0, 0].tolist() == [100, 100, 100]


def test_missing_device_says_which_and_why(tmp_path, capsys):
    config = lab_with_left_source(tmp_path, "/dev/video97")
    err = capture_error(capsys, config, tmp_path / "left.png")
    assert "camera left: /dev/video97: no such device (plugged in? v4l2-ctl --list-devices)" in err


def test_device_opencv_cannot_open_says_so(tmp_path, capsys):
    config = lab_with_left_source(tmp_path, "/dev/null")
    err = capture_error(capsys, config, tmp_path / "left.png")
    assert "camera left: /dev/null: OpenCV cannot open it" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root may open any device")
def test_unreadable_device_says_permission(tmp_path, capsys):
    device = tmp_path / "video0"
    device.touch(mode=0)
    config = lab_with_left_source(tmp_path, str(device))
    err = capture_error(capsys, config, tmp_path / "left.png")
    assert "permission denied (add yourself to the video group" in err


# --- against the emulated lab -----------------------------------------------------------------


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Iterator[EmulatedLab]:
    with EmulatedLab(tmp_path_factory.mktemp("capture-lab"), "paper", nodes=("emulator",)) as lab:
        yield lab


def stage(lab: EmulatedLab, scene: SimScene) -> None:
    assert lab.bus.request(lab.bus.keys.sim_scene, scene, SimScene) == scene


def capture(lab: EmulatedLab, out: Path, *more: str) -> subprocess.CompletedProcess[str]:
    return nsblab(
        "capture", "--config", str(lab.lab_path), "--camera", "left", "--out", str(out), *more
    )


def test_capture_from_sim_has_stamp_and_measured_rate(lab, tmp_path):
    out = tmp_path / "left.png"
    before = time.time()
    done = capture(lab, out, "--frames", "8", "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    period = lab.lab.cameras[0].period_s
    assert report["frames"] == 8 and report["averaged"] == 8
    assert report["size"] == [1280, 960]
    assert report["fps"] == pytest.approx(1 / period, rel=0.3)
    assert before - 1 < report["first_stamp"] < time.time()
    assert 60 < report["mean_grey"] < 220 and report["contrast"] > 8
    with Image.open(out) as png:
        assert png.size == (1280, 960)
        assert png.info["nsblab:stamp"].endswith(f"({report['first_stamp']:.6f})")
    line = capture(lab, tmp_path / "one.png")
    assert line.returncode == 0, line.stderr
    assert line.stdout.startswith("left: 1 frame, 1280×960, captured ")
    assert "fps measured (period 0.0" in line.stdout and line.stdout.strip().endswith("one.png")


def test_dark_camera_is_captured_dark_and_silent_one_names_the_key(lab, tmp_path):
    try:
        stage(lab, SimScene(dark=["left"], by="test"))
        time.sleep(0.3)  # frames rendered before the staging are still on their way
        dark = capture(lab, tmp_path / "dark.png", "--frames", "2", "--json")
        assert dark.returncode == 0, dark.stderr
        report = json.loads(dark.stdout)
        assert report["mean_grey"] < 10 and report["contrast"] < 3
        stage(lab, SimScene(silent=["left"], by="test"))
        time.sleep(0.3)
        silent = capture(lab, tmp_path / "silent.png", "--timeout", "1.5")
        assert silent.returncode == 2
        assert silent.stderr.count("\n") == 1, silent.stderr
        key = f"nsblab/{lab.lab.lab}/sim/camera/left"
        assert f"camera left: no frame on {key} in 1.5 s (is the emulated lab running?)" in (
            silent.stderr
        )
        assert not (tmp_path / "silent.png").exists()
    finally:
        stage(lab, SimScene(by="test"))


def test_staged_references_are_captured_and_calibrate(lab, tmp_path):
    layout = arena_layout(lab.lab)
    cards = [RefCard(id=m.id, x=m.x, y=m.y, z=m.z, size=m.size) for m in layout]
    try:
        stage(lab, SimScene(references=cards, robots_visible=False, by="test"))
        time.sleep(0.3)
        done = capture(lab, tmp_path / "left.png", "--frames", "4")
        assert done.returncode == 0, done.stderr
    finally:
        stage(lab, SimScene(by="test"))
    image = cv2.imread(str(tmp_path / "left.png"))
    cal = calibrate_image(image, layout, lab.lab.vision, "left")
    assert cal.outliers == [] and len(cal.markers_used) >= 8
    assert cal.rms_px < 1.0 and cal.rms_mm < 2.0
    robot_ids = {r.marker_id for r in lab.lab.robots}
    assert not robot_ids & {d.marker_id for d in MarkerDetector(lab.lab.vision).detect(image)}


def test_covered_marker_is_missing_from_the_capture(lab, tmp_path):
    def seen(name: str) -> set[int]:
        done = capture(lab, tmp_path / name)
        assert done.returncode == 0, done.stderr
        image = cv2.imread(str(tmp_path / name))
        return {d.marker_id for d in MarkerDetector(lab.lab.vision).detect(image)}

    before = seen("before.png")
    robot = next(r for r in lab.lab.robots if r.marker_id in before)
    try:
        stage(lab, SimScene(covered=[robot.id], by="test"))
        time.sleep(0.3)
        assert seen("covered.png") == before - {robot.marker_id}
    finally:
        stage(lab, SimScene(by="test"))
