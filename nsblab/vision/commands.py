"""``nsblab calibrate`` and ``nsblab locate``: the localizer on still images.

``nsblab calibrate --config FILE --camera ID --image IMG --reference REF [--out FILE]`` fits the
camera's projection from one image of reference markers (see ``nsblab.vision.calibration``) and
writes the calibration file: ``--out``, else the camera's ``calibration:`` path in the config
(relative to the config file). REF markers without a ``size`` take the first robot's
``marker_size_m`` (or ``--marker-size``). A lens is modelled with the camera's configured
``intrinsics``, or with intrinsics estimated from ChArUco board images (``--charuco IMG…``,
``--board``, ``--square``, ``--marker``); either way they are stored in the calibration file and
the corners are undistorted with them. A lens that shows in the reference markers without
intrinsics is refused (``--force`` keeps the calibration, with a warning in the file and in
``vision/status``).

``nsblab locate --config FILE IMAGE [IMAGE]`` runs the localizer on one image per camera, in the
config's camera order, and prints the pose set as JSON: ``{"robots": [{"id", "x", "y", "theta",
"cameras"}], "target": {"x", "y"} or null, "warnings": [...]}`` — x, y of the wheel-axle centre
in metres, theta in radians. Calibrations come from the cameras' ``calibration:`` paths or
``--calibration CAM=FILE``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from nsblab.config.loader import load_config, resolve_config_path
from nsblab.config.schema import Camera, Lab
from nsblab.errors import UserError
from nsblab.vision.calibration import CameraCalibration
from nsblab.vision.charuco import intrinsics_from_charuco
from nsblab.vision.fitting import LENS_EVIDENT_PX, calibrate_image
from nsblab.vision.localizer import Localizer
from nsblab.vision.reference import load_reference
from nsblab.vision.sources import Frame, read_image


def register(subparsers: argparse._SubParsersAction) -> None:
    calibrate = subparsers.add_parser(
        "calibrate",
        help="fit a camera's image→floor mapping from an image of reference markers",
        description="Fit a camera's projection from one image of reference markers at known "
        "floor positions and write its calibration file.",
    )
    calibrate.add_argument("--config", required=True, help="lab file or built-in name")
    calibrate.add_argument("--camera", required=True, help="camera id in the config")
    calibrate.add_argument(
        "--image", required=True, type=Path, help="image of the reference markers"
    )
    calibrate.add_argument(
        "--reference", required=True, type=Path, help="REF: YAML list of {id, x, y, z} (m)"
    )
    calibrate.add_argument("--out", type=Path, help="calibration file to write")
    calibrate.add_argument("--marker-size", type=float, help="side of REF markers without size (m)")
    calibrate.add_argument(
        "--inlier-px", type=float, default=2.0, help="RANSAC inlier threshold (px, default 2)"
    )
    calibrate.add_argument(
        "--force",
        action="store_true",
        help="keep the calibration even though the markers show a lens and no intrinsics are "
        "configured (the file and vision/status then carry a warning)",
    )
    calibrate.add_argument(
        "--lens-threshold-px",
        type=float,
        default=LENS_EVIDENT_PX,
        help="radial displacement at the image corners (px) above which a lens counts as "
        f"evident (default {LENS_EVIDENT_PX:g})",
    )
    charuco = calibrate.add_argument_group(
        "lens intrinsics from ChArUco images (optional; else the camera's config intrinsics)"
    )
    charuco.add_argument("--charuco", nargs="+", type=Path, metavar="IMG", help="board images")
    charuco.add_argument("--board", default="7x5", help="squares, COLUMNSxROWS (default 7x5)")
    charuco.add_argument("--square", type=float, default=0.04, help="square side (m)")
    charuco.add_argument("--marker", type=float, default=0.03, help="marker side (m)")
    calibrate.set_defaults(func=run_calibrate)

    locate = subparsers.add_parser(
        "locate",
        help="print the robots' and the target's floor poses seen in still images",
        description="Run the localizer on one image per camera (in the config's camera order) "
        "and print the pose set as JSON.",
    )
    locate.add_argument("--config", required=True, help="lab file or built-in name")
    locate.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    locate.add_argument(
        "--calibration",
        action="append",
        default=[],
        metavar="CAM=FILE",
        help="calibration file of a camera (overrides the config's path; repeatable)",
    )
    locate.set_defaults(func=run_locate)


# --- calibrate ------------------------------------------------------------------------------


def run_calibrate(args: argparse.Namespace) -> int:
    lab, config_dir = _load(args.config)
    index, camera = _camera(lab, args.camera, args.config)
    out = args.out
    if out is None:
        if camera.calibration is None:
            raise UserError(
                f"camera {camera.id}: no --out given and cameras[{index}].calibration is not set "
                f"in {args.config}"
            )
        out = config_dir / camera.calibration
    image = _read(args.image)
    if args.marker_size is not None and args.marker_size <= 0:
        raise UserError("--marker-size must be positive (metres)")
    size = args.marker_size if args.marker_size is not None else lab.robots[0].marker_size_m
    reference = load_reference(args.reference, default_size=size)
    intrinsics = camera.intrinsics
    if args.charuco:
        intrinsics, rms = intrinsics_from_charuco(
            [_read(path) for path in args.charuco],
            _board(args.board),
            args.square,
            args.marker,
            lab.vision.aruco_dictionary,
        )
        print(
            f"{camera.id}: intrinsics from {len(args.charuco)} ChArUco image(s): "
            f"fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} cx {intrinsics.cx:.1f} "
            f"cy {intrinsics.cy:.1f} px, rms {rms:.3f} px"
        )
    if args.lens_threshold_px <= 0:
        raise UserError("--lens-threshold-px must be positive (px)")
    calibration = calibrate_image(
        image,
        reference,
        lab.vision,
        camera.id,
        intrinsics,
        args.inlier_px,
        force=args.force,
        lens_threshold_px=args.lens_threshold_px,
    )
    calibration.source = {"image": str(args.image), "reference": str(args.reference)}
    height, width = image.shape[:2]
    if (width, height) != (camera.width, camera.height):
        print(
            f"note: {args.image} is {width}×{height}, "
            f"the config says {camera.width}×{camera.height}",
            file=sys.stderr,
        )
    for warning in calibration.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    try:
        calibration.save(out)
    except OSError as exc:
        raise UserError(f"{out}: cannot write the calibration: {exc.strerror or exc}") from exc
    print(
        f"{camera.id}: {len(calibration.markers_used)} reference markers used"
        f" (outliers {calibration.outliers or 'none'}, not seen {calibration.not_seen or 'none'}),"
        f" {calibration.method}; reprojection rms {calibration.rms_px:.3f} px"
        f" (max {calibration.max_px:.3f}), on the floor rms {calibration.rms_mm:.3f} mm"
        f" (max {calibration.max_mm:.3f}) → {out}"
    )
    return 0


# --- locate ---------------------------------------------------------------------------------


def run_locate(args: argparse.Namespace) -> int:
    lab, config_dir = _load(args.config)
    if not lab.cameras:
        raise UserError(f"{args.config}: no cameras configured")
    if len(args.images) != len(lab.cameras):
        order = ", ".join(c.id for c in lab.cameras)
        raise UserError(
            f"got {len(args.images)} image(s) but {args.config} has {len(lab.cameras)} camera(s): "
            f"give one image per camera, in this order: {order}"
        )
    calibrations = _calibrations(lab, config_dir, args.config, args.calibration)
    frames = [
        Frame(camera.id, 0.0, _read(path), origin=str(path))
        for camera, path in zip(lab.cameras, args.images, strict=True)
    ]
    for camera, frame, path in zip(lab.cameras, frames, args.images, strict=True):
        expected = calibrations[camera.id].image_size
        size = (frame.image.shape[1], frame.image.shape[0])  # type: ignore[union-attr]
        if size != expected:
            raise UserError(
                f"{path}: image is {size[0]}×{size[1]} but camera {camera.id} was calibrated "
                f"at {expected[0]}×{expected[1]}"
            )
    with Localizer(lab, calibrations) as localizer:
        poses = localizer.locate(frames)
    result = {
        "robots": [
            {"id": r.id, "x": r.x, "y": r.y, "theta": r.theta, "cameras": r.cameras}
            for r in poses.robots
        ],
        "target": None if poses.target is None else {"x": poses.target.x, "y": poses.target.y},
        "warnings": poses.warnings,
    }
    print(json.dumps(result, indent=2))
    return 0


def _calibrations(
    lab: Lab, config_dir: Path, config_name: str, options: list[str]
) -> dict[str, CameraCalibration]:
    given: dict[str, Path] = {}
    ids = [c.id for c in lab.cameras]
    for option in options:
        cam, sep, file = option.partition("=")
        if not sep or not cam or not file:
            raise UserError(f"--calibration {option!r}: expected CAM=FILE")
        if cam not in ids:
            raise UserError(
                f"--calibration {option!r}: no camera {cam!r} (cameras: {', '.join(ids)})"
            )
        given[cam] = Path(file)
    out = {}
    for index, camera in enumerate(lab.cameras):
        path = given.get(camera.id)
        if path is None and camera.calibration is not None:
            path = config_dir / camera.calibration
        if path is None:
            raise UserError(
                f"camera {camera.id}: no calibration: set cameras[{index}].calibration in "
                f"{config_name} or pass --calibration {camera.id}=FILE (see nsblab calibrate)"
            )
        calibration = CameraCalibration.load(path)
        if calibration.camera_id != camera.id:
            print(
                f"note: {path} was written for camera {calibration.camera_id}, "
                f"used for {camera.id}",
                file=sys.stderr,
            )
        out[camera.id] = calibration
    return out


# --- shared ---------------------------------------------------------------------------------


def _load(config: str) -> tuple[Lab, Path]:
    lab = load_config(config)
    return lab, resolve_config_path(config).resolve().parent


def _camera(lab: Lab, camera_id: str, config: str) -> tuple[int, Camera]:
    for index, camera in enumerate(lab.cameras):
        if camera.id == camera_id:
            return index, camera
    known = ", ".join(c.id for c in lab.cameras) or "none"
    raise UserError(f"--camera {camera_id}: no such camera in {config} (cameras: {known})")


def _board(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not sep or not cols.isdigit() or not rows.isdigit() or min(int(cols), int(rows)) < 2:
        raise UserError(f"--board {text!r}: expected COLUMNSxROWS, e.g. 7x5")
    return int(cols), int(rows)


def _read(path: Path):
    image = read_image(path)
    if image is None:
        reason = (
            "no such file"
            if not path.exists()
            else "not a readable image (corrupt or not an image)"
        )
        raise UserError(f"{path}: {reason}")
    return image
