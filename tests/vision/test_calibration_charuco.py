"""Lens intrinsics from ChArUco images, then the reference fit and locate through that lens."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import yaml

from nsblab.cli import main
from nsblab.config import load_config
from nsblab.config.loader import builtin_configs
from nsblab.config.schema import Intrinsics
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.sim_backend.world import World
from nsblab.vision.calibration import CalibrationError
from nsblab.vision.charuco import intrinsics_from_charuco

pytestmark = pytest.mark.slow  # real processes or wall-clock waits

SQUARES, SQUARE_M, MARKER_M = (7, 5), 0.04, 0.03
TEXTURE_PX_PER_M = 4000


def _charuco_views(k: np.ndarray, dist: np.ndarray, size: tuple[int, int], count: int, seed: int):
    """Views of a ChArUco board through the lens (K, dist): each pixel samples the board where
    its undistorted ray meets the board plane."""
    board = cv2.aruco.CharucoBoard(
        SQUARES, SQUARE_M, MARKER_M, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    )
    ppm = TEXTURE_PX_PER_M
    texture = board.generateImage(
        (int(SQUARES[0] * SQUARE_M * ppm), int(SQUARES[1] * SQUARE_M * ppm))
    )
    to_board = np.array([[1 / ppm, 0, 0.5 / ppm], [0, 1 / ppm, 0.5 / ppm], [0, 0, 1.0]])
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pixels, k, dist, P=k).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    half = np.array([SQUARES[0] * SQUARE_M, SQUARES[1] * SQUARE_M, 0.0]) / 2
    views = []
    for n in range(count):
        # board centres spread over the whole image (a lens model is only known where seen)
        r, _ = cv2.Rodrigues(rng.uniform([-0.6, -0.6, -0.5], [0.6, 0.6, 0.5]))
        spot = [(0.5, 0.5), (0.2, 0.2), (0.8, 0.2), (0.2, 0.8), (0.8, 0.8)][n % 5]
        jitter = rng.uniform(-0.05, 0.05, 2) * w
        pixel = np.array([spot[0] * w + jitter[0], spot[1] * h + jitter[1], 1.0])
        depth = rng.uniform(0.9, 1.2) * k[0, 0] * 0.3 / w  # the board fills ~⅓ of the width
        t = depth * np.linalg.solve(k, pixel) - r @ half
        homography = k @ np.column_stack([r[:, 0], r[:, 1], t]) @ to_board
        q = np.column_stack([ideal, np.ones(len(ideal))]) @ np.linalg.inv(homography).T
        maps = (q[:, :2] / q[:, 2:]).astype(np.float32).reshape(h, w, 2)
        view = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderValue=190)
        views.append(cv2.GaussianBlur(view, (0, 0), 0.7))
    return views


def _lens(camera) -> tuple[np.ndarray, np.ndarray]:
    f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
    k = np.array([[f, 0, (camera.width - 1) / 2], [0, f, (camera.height - 1) / 2], [0, 0, 1.0]])
    return k, np.array([-0.15, 0.04, 0.0008, -0.0004, 0.0])


def test_intrinsics_from_charuco_views():
    k = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
    views = _charuco_views(k, dist, (640, 480), 15, seed=0)
    intrinsics, rms = intrinsics_from_charuco(views, SQUARES, SQUARE_M, MARKER_M, "DICT_4X4_50")
    assert rms < 0.5
    assert intrinsics.fx == pytest.approx(600, rel=0.02)
    assert intrinsics.cx == pytest.approx(319.5, abs=3)
    # held-out views: the fitted lens reprojects the board's corners as well as in training
    board = cv2.aruco.CharucoBoard(
        SQUARES, SQUARE_M, MARKER_M, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    )
    detector = cv2.aruco.CharucoDetector(board)
    fitted = np.array(
        [[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1]]
    )
    fitted_dist = np.array(intrinsics.dist)
    ignored = []
    for view in _charuco_views(k, dist, (640, 480), 5, seed=99):
        corners, ids, _, _ = detector.detectBoard(view)
        obj, img = board.matchImagePoints(corners, ids)
        ok, rvec, tvec = cv2.solvePnP(obj, img, fitted, fitted_dist)
        again, _ = cv2.projectPoints(obj, rvec, tvec, fitted, fitted_dist)
        img = img.reshape(-1, 2)
        residual = again.reshape(-1, 2) - img
        assert ok and np.sqrt(np.mean(np.sum(residual**2, axis=1))) < 0.5
        # the same with the lens ignored, for comparison
        ok, rvec, tvec = cv2.solvePnP(obj, img, fitted, None)
        naive, _ = cv2.projectPoints(obj, rvec, tvec, fitted, None)
        ignored.append(np.abs(naive.reshape(-1, 2) - img).max())
    assert max(ignored) > 2.0  # the lens matters in the views off the centre


def test_too_few_board_views_is_a_clear_error():
    blank = [np.full((480, 640), 200, np.uint8)] * 4
    with pytest.raises(CalibrationError, match=r"only 0 of 4 image\(s\) show the 7×5 board"):
        intrinsics_from_charuco(blank, SQUARES, SQUARE_M, MARKER_M, "DICT_4X4_50")
    with pytest.raises(CalibrationError, match="smaller than the square"):
        intrinsics_from_charuco(blank, SQUARES, 0.03, 0.04, "DICT_4X4_50")


def test_calibrate_with_charuco_then_locate_through_the_lens(tmp_path, capsys):
    """The config knows nothing of the lens: ChArUco images tell calibrate, locate uses it."""
    plain = load_config("paper")
    lens_lab = plain.model_copy(deep=True)  # what the hardware really is: a distorting lens
    for camera in lens_lab.cameras:
        k, dist = _lens(camera)
        camera.intrinsics = Intrinsics(
            fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2], dist=dist.tolist()
        )
    world = World(lens_lab)
    config = yaml.safe_load(builtin_configs()["paper"].read_text())
    for camera in config["cameras"]:
        camera["calibration"] = f"{camera['id']}.yaml"
    config_path = tmp_path / "lab.yaml"
    config_path.write_text(yaml.safe_dump(config))
    images = []
    for n, camera in enumerate(lens_lab.cameras):
        virtual = VirtualCamera(camera, lens_lab, seed=n)
        layout = reference_layout(lens_lab, camera)
        cv2.imwrite(str(tmp_path / f"{camera.id}-ref.png"), virtual.render_reference(layout))
        rows = [{"id": i, "x": x, "y": y, "z": z} for i, x, y, z in layout]
        (tmp_path / f"{camera.id}-ref.yaml").write_text(yaml.safe_dump(rows))
        k, dist = _lens(camera)
        boards = []
        for j, view in enumerate(
            _charuco_views(k, dist, (camera.width, camera.height), 15, seed=n)
        ):
            boards.append(str(tmp_path / f"{camera.id}-board-{j}.png"))
            cv2.imwrite(boards[-1], view)
        args = ["calibrate", "--config", str(config_path), "--camera", camera.id]
        args += ["--image", str(tmp_path / f"{camera.id}-ref.png")]
        args += ["--reference", str(tmp_path / f"{camera.id}-ref.yaml"), "--charuco", *boards]
        assert main(args) == 0
        images.append(str(tmp_path / f"{camera.id}.png"))
        cv2.imwrite(images[-1], virtual.render(world))
    saved = yaml.safe_load((tmp_path / "left.yaml").read_text())
    assert saved["method"].startswith("pnp") and len(saved["intrinsics"]["dist"]) == 5
    capsys.readouterr()
    assert main(["locate", "--config", str(config_path), *images]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["robots"]) == len(lens_lab.robots)
    for robot, (x, y, _) in zip(result["robots"], world.poses, strict=True):
        assert math.hypot(robot["x"] - x, robot["y"] - y) < 0.003
