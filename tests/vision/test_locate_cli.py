"""``nsblab calibrate`` and ``nsblab locate`` on rendered images, and their one-line errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import cv2
import pytest
import yaml

from nsblab.cli import main
from nsblab.config import load_config
from nsblab.config.loader import builtin_configs
from nsblab.config.schema import Intrinsics
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.sim_backend.world import World


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture(scope="module")
def shots(tmp_path_factory, lab):
    """The paper lab's views and reference images with REF files, as PNG/YAML on disk."""
    folder = tmp_path_factory.mktemp("shots")
    world = World(lab)
    for k, camera in enumerate(lab.cameras):
        virtual = VirtualCamera(camera, lab, seed=10 + k)
        layout = reference_layout(lab, camera)
        cv2.imwrite(str(folder / f"{camera.id}.png"), virtual.render(world))
        cv2.imwrite(str(folder / f"{camera.id}-ref.png"), virtual.render_reference(layout))
        rows = [{"id": i, "x": x, "y": y, "z": z} for i, x, y, z in layout]
        (folder / f"{camera.id}-ref.yaml").write_text(yaml.safe_dump(rows))
    return folder, world


@pytest.fixture(scope="module")
def calibrated(shots):
    """Both cameras calibrated with the command, into the shots folder."""
    folder, _ = shots
    for cam in ("left", "right"):
        code = main(
            [
                "calibrate",
                "--config",
                "paper",
                "--camera",
                cam,
                "--image",
                str(folder / f"{cam}-ref.png"),
                "--reference",
                str(folder / f"{cam}-ref.yaml"),
                "--out",
                str(folder / f"{cam}-cal.yaml"),
            ]
        )
        assert code == 0
    return folder


def _locate_args(folder, *extra):
    return [
        "locate",
        "--config",
        "paper",
        str(folder / "left.png"),
        str(folder / "right.png"),
        "--calibration",
        f"left={folder / 'left-cal.yaml'}",
        "--calibration",
        f"right={folder / 'right-cal.yaml'}",
        *extra,
    ]


def test_calibrate_writes_a_calibration_with_its_error(calibrated, capsys):
    data = yaml.safe_load((calibrated / "left-cal.yaml").read_text())
    assert data["camera"] == "left" and data["image_size"] == [1280, 960]
    assert data["reprojection_error"]["rms_px"] < 0.6
    assert data["reprojection_error"]["rms_mm"] < 1.0
    assert len(data["projection"]) == 3 and len(data["projection"][0]) == 4


def test_locate_prints_the_poses_as_json(calibrated, shots, lab, capsys):
    _, world = shots
    capsys.readouterr()
    assert main(_locate_args(calibrated)) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"robots", "target", "warnings"}
    assert result["warnings"] == []
    assert [r["id"] for r in result["robots"]] == [r.id for r in lab.robots]
    for robot, (x, y, theta) in zip(result["robots"], world.poses, strict=True):
        assert set(robot) == {"id", "x", "y", "theta", "cameras"}
        assert math.hypot(robot["x"] - x, robot["y"] - y) < 0.002
        assert abs(math.remainder(robot["theta"] - theta, 2 * math.pi)) < math.radians(1)
        assert robot["cameras"]
    tx, ty = world.target.position
    assert math.hypot(result["target"]["x"] - tx, result["target"]["y"] - ty) < 0.003


def test_calibration_paths_from_the_config_relative_to_it(calibrated, tmp_path, capsys):
    config = yaml.safe_load(builtin_configs()["paper"].read_text())
    for camera in config["cameras"]:
        camera["calibration"] = f"calib/{camera['id']}.yaml"
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(config))
    for cam in ("left", "right"):
        assert (
            main(
                [
                    "calibrate",
                    "--config",
                    str(path),
                    "--camera",
                    cam,
                    "--image",
                    str(calibrated / f"{cam}-ref.png"),
                    "--reference",
                    str(calibrated / f"{cam}-ref.yaml"),
                ]
            )
            == 0
        )
        assert (tmp_path / "calib" / f"{cam}.yaml").exists()
    capsys.readouterr()
    args = [
        "locate",
        "--config",
        str(path),
        str(calibrated / "left.png"),
        str(calibrated / "right.png"),
    ]
    assert main(args) == 0
    assert len(json.loads(capsys.readouterr().out)["robots"]) == 6


def _error(args, capsys) -> str:
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_locate_errors_are_one_line_naming_the_file(calibrated, tmp_path, capsys):
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    args = _locate_args(calibrated)
    args[3] = str(corrupt)
    err = _error(args, capsys)
    assert str(corrupt) in err and "not a readable image" in err

    args = _locate_args(calibrated)
    args[4] = str(tmp_path / "nowhere.png")
    assert "nowhere.png: no such file" in _error(args, capsys)

    args = _locate_args(calibrated)
    del args[4]
    assert "got 1 image(s) but paper has 2 camera(s)" in _error(args, capsys)

    err = _error(["locate", "--config", "paper", str(corrupt), str(corrupt)], capsys)
    assert "camera left: no calibration" in err and "--calibration left=FILE" in err

    bad_cal = tmp_path / "bad-cal.yaml"
    bad_cal.write_text("format: nsblab-camera-calibration/1\ncamera: left\n")
    args = _locate_args(calibrated)
    args[6] = f"left={bad_cal}"
    assert f"{bad_cal}: missing field" in _error(args, capsys)

    args = _locate_args(calibrated)
    args[6] = "left"
    assert "expected CAM=FILE" in _error(args, capsys)

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(calibrated / "left.png")), (640, 480)))
    args = _locate_args(calibrated)
    args[3] = str(small)
    assert "small.png: image is 640×480 but camera left was calibrated at 1280×960" in _error(
        args, capsys
    )


def test_calibrate_errors_are_one_line(calibrated, tmp_path, capsys):
    base = [
        "calibrate",
        "--config",
        "paper",
        "--camera",
        "left",
        "--image",
        str(calibrated / "left-ref.png"),
        "--reference",
        str(calibrated / "left-ref.yaml"),
        "--out",
        str(tmp_path / "out.yaml"),
    ]
    args = list(base)
    args[4] = "middle"
    assert "--camera middle: no such camera in paper (cameras: left, right)" in _error(args, capsys)
    args = list(base)
    args[6] = str(calibrated / "left-ref.yaml")  # not an image
    assert "left-ref.yaml: not a readable image" in _error(args, capsys)
    args = list(base)
    args[6] = str(calibrated / "left.png")  # robots, no reference markers
    assert "reference marker(s) seen" in _error(args, capsys)
    args = list(base[:-2])
    assert "no --out given and cameras[0].calibration is not set" in _error(args, capsys)
    bad_ref = tmp_path / "ref.yaml"
    bad_ref.write_text("- {id: 1, x: 0}\n")
    args = list(base)
    args[8] = str(bad_ref)
    assert f"{bad_ref}: markers[0]: missing y, z" in _error(args, capsys)


@pytest.mark.slow
def test_the_console_script_runs_locate(calibrated):
    """The installed ``nsblab`` entry point, as a user runs it."""
    done = subprocess.run(
        [sys.executable, "-m", "nsblab", *_locate_args(calibrated)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout)["robots"]) == 6


@pytest.mark.slow
def test_calibrate_refuses_a_lens_without_intrinsics_unless_forced(lab, tmp_path, capsys):
    lens = lab.model_copy(deep=True)
    camera = lens.cameras[0]
    f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
    camera.intrinsics = Intrinsics(
        fx=f, fy=f, cx=(camera.width - 1) / 2, cy=(camera.height - 1) / 2, dist=[-0.045, 0, 0, 0, 0]
    )
    layout = reference_layout(lens, camera)
    image, ref = tmp_path / "lens-ref.png", tmp_path / "lens-ref.yaml"
    cv2.imwrite(str(image), VirtualCamera(camera, lens, seed=4).render_reference(layout))
    ref.write_text(yaml.safe_dump([{"id": i, "x": x, "y": y, "z": z} for i, x, y, z in layout]))
    out = tmp_path / "left.yaml"
    args = [
        "calibrate",
        "--config",
        "paper",
        "--camera",
        "left",
        "--image",
        str(image),
        "--reference",
        str(ref),
        "--out",
        str(out),
    ]
    error = _error(args, capsys)
    assert "lens distortion" in error and "--charuco" in error and "intrinsics" in error
    assert not out.exists()
    assert main([*args, "--force"]) == 0
    assert (
        "warning: camera left: the reference markers show lens distortion"
        in capsys.readouterr().err
    )
    written = yaml.safe_load(out.read_text())
    assert "lens distortion" in written["warnings"][0]
    assert written["residuals"]["radial_px_at_corner"] < -10
