"""Calibration from rendered reference-marker images: fit, parallax, outliers, files, errors."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml

from nsblab.camera_model import marker_corners
from nsblab.config import load_config
from nsblab.config.schema import Intrinsics, Lab
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.vision.calibration import CalibrationError, CameraCalibration, LensError
from nsblab.vision.detect import MarkerDetector, offset_edges
from nsblab.vision.fitting import calibrate_image, fit_calibration
from nsblab.vision.localizer import Localizer
from nsblab.vision.node import load_calibrations
from nsblab.vision.reference import ReferenceMarker, load_reference, save_reference
from tests.support.realcam import realistic_cameras


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture(scope="module")
def camera(lab):
    return VirtualCamera(lab.cameras[0], lab, seed=3)


@pytest.fixture(scope="module")
def layout(lab, camera):
    return reference_layout(lab, lab.cameras[0])


@pytest.fixture(scope="module")
def reference_image(camera, layout):
    return camera.render_reference(layout)


def _reference(lab, layout, changes: dict | None = None) -> list[ReferenceMarker]:
    size = lab.robots[0].marker_size_m
    refs = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in layout]
    changes = changes or {}
    return [ReferenceMarker(**{**m.__dict__, **changes.get(m.id, {})}) for m in refs]


@pytest.fixture(scope="module")
def calibration(lab, layout, reference_image):
    return calibrate_image(reference_image, _reference(lab, layout), lab.vision, "left")


def _grid(lab, z: float) -> np.ndarray:
    xs = np.linspace(0.05, 0.95, 10)
    ys = np.linspace(0.1, 1.4, 10)
    return np.array([[x, y, z] for x in xs for y in ys])


def _in_image(camera, uv: np.ndarray) -> np.ndarray:
    return np.all((uv >= 0) & (uv <= [camera.width - 1, camera.height - 1]), axis=1)


def test_reference_corners_follow_the_shared_convention():
    # direction 90°: up along +y, the marker reads upright in a top view
    corners = marker_corners(1.0, 2.0, 0.0, math.pi / 2, 0.04)[:, :2]
    assert np.allclose(corners, [[0.98, 2.02], [1.02, 2.02], [1.02, 1.98], [0.98, 1.98]])


def test_fit_recovers_the_camera_and_maps_every_height(lab, camera, calibration):
    # edges refinement, sensor model σ 0.4: 0.10 / 0.22 px, 0.13 mm (contour: 0.36 / 0.94, 0.45)
    assert calibration.rms_px < 0.2 and calibration.max_px < 0.5
    assert calibration.rms_mm < 0.3
    assert calibration.outliers == [] and calibration.not_seen == []
    assert np.linalg.norm(calibration.camera_centre - camera.position) < 0.01
    for z in (0.0, lab.robots[0].marker_height_m, lab.target.height_m):
        grid = _grid(lab, z)
        uv = camera.project(grid)
        keep = _in_image(camera, uv)
        error = np.linalg.norm(calibration.to_plane(uv[keep], z) - grid[keep, :2], axis=1)
        assert error.max() < 0.001, f"z = {z}: {1000 * error.max():.2f} mm"


def test_marker_height_matters_parallax_would_bias_the_floor_homography(lab, camera, calibration):
    """Mapping a 5 cm high marker with the floor's homography errs by centimetres at the edges."""
    z = lab.robots[0].marker_height_m
    grid = _grid(lab, z)
    uv = camera.project(grid)
    keep = _in_image(camera, uv)
    floor = np.linalg.norm(calibration.to_plane(uv[keep], 0.0) - grid[keep, :2], axis=1)
    right = np.linalg.norm(calibration.to_plane(uv[keep], z) - grid[keep, :2], axis=1)
    assert floor.max() > 0.015
    assert right.max() < 0.001


def test_a_misplaced_reference_marker_is_rejected(lab, layout, reference_image, camera):
    moved = layout[5][0]
    x = layout[5][1]
    refs = _reference(lab, layout, {moved: {"x": x + 0.03}})
    cal = calibrate_image(reference_image, refs, lab.vision, "left")
    assert cal.outliers == [moved]
    assert moved not in cal.markers_used
    assert np.linalg.norm(cal.camera_centre - camera.position) < 0.01


def test_unseen_reference_markers_are_listed(lab, layout, reference_image):
    refs = [*_reference(lab, layout), ReferenceMarker(49, 0.5, 0.5, 0.0, 0.04)]
    cal = calibrate_image(reference_image, refs, lab.vision, "left")
    assert cal.not_seen == [49]


def test_coplanar_references_need_intrinsics(lab, camera, layout):
    flat = [(i, x, y, 0.0) for i, x, y, _ in layout]
    image = camera.render_reference(flat)
    refs = [ReferenceMarker(i, x, y, z, lab.robots[0].marker_size_m) for i, x, y, z in flat]
    with pytest.raises(CalibrationError, match="second height"):
        calibrate_image(image, refs, lab.vision, "left")
    k = camera.K
    intrinsics = Intrinsics(fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2])
    cal = calibrate_image(image, refs, lab.vision, "left", intrinsics)
    assert cal.method.startswith("pnp")
    assert np.linalg.norm(cal.camera_centre - camera.position) < 0.005
    z = lab.robots[0].marker_height_m
    grid = _grid(lab, z)
    uv = camera.project(grid)
    keep = _in_image(camera, uv)
    error = np.linalg.norm(cal.to_plane(uv[keep], z) - grid[keep, :2], axis=1)
    assert error.max() < 0.001


def test_too_few_markers_is_a_clear_error(lab, camera, layout):
    image = camera.render_reference(layout[:2])
    refs = _reference(lab, layout[:2])
    with pytest.raises(CalibrationError, match=r"only 2 reference marker\(s\) seen"):
        calibrate_image(image, refs, lab.vision, "left")


def test_contour_corners_are_unbiased_after_the_edge_correction(lab, camera, layout):
    image = camera.render_reference(layout)
    truth = {m.id: camera.project(m.corners()) for m in _reference(lab, layout)}
    contour = lab.vision.model_copy(update={"corner_refinement": "contour"})
    detections = MarkerDetector(contour).detect(image)
    radial, radial_raw = [], []
    for d in detections:
        t = truth[d.marker_id]
        out = (t - t.mean(axis=0)) / np.linalg.norm(t - t.mean(axis=0), axis=1, keepdims=True)
        radial.append(np.sum((d.corners - t) * out, axis=1))
        raw = offset_edges(d.corners, -0.5)  # what CORNER_REFINE_CONTOUR gave
        radial_raw.append(np.sum((raw - t) * out, axis=1))
    assert abs(np.mean(radial)) < 0.15  # corrected: no systematic pull
    assert np.mean(radial_raw) < -0.4  # raw contour fit: corners pulled inward


def test_offset_edges_moves_each_edge_by_delta():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert np.allclose(offset_edges(square, 1.0), [[-1, -1], [11, -1], [11, 11], [-1, 11]])
    assert np.allclose(offset_edges(square[::-1], 1.0), [[-1, 11], [11, 11], [11, -1], [-1, -1]])


# --- files ----------------------------------------------------------------------------------


def test_calibration_file_round_trip(tmp_path, calibration):
    path = tmp_path / "calib" / "left.yaml"
    calibration.save(path)
    loaded = CameraCalibration.load(path)
    assert loaded.camera_id == "left" and loaded.image_size == calibration.image_size
    p0 = calibration.projection / np.linalg.norm(calibration.projection)
    assert np.allclose(loaded.projection, p0, atol=1e-10)
    uv = np.array([[100.0, 200.0], [640.0, 480.0]])
    assert np.allclose(loaded.to_plane(uv, 0.05), calibration.to_plane(uv, 0.05), atol=1e-9)
    data = yaml.safe_load(path.read_text())
    assert data["reprojection_error"]["rms_px"] == pytest.approx(calibration.rms_px, abs=1e-4)
    assert np.allclose(data["camera_centre_m"], calibration.camera_centre, atol=1e-6)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[1, 2", "not valid YAML"),
        ("format: something-else\n", "not an nsblab camera calibration"),
        ("format: nsblab-camera-calibration/1\ncamera: left\nimage_size: [4, 3]\n", "projection"),
        (
            "format: nsblab-camera-calibration/1\ncamera: l\nimage_size: [4, 3]\n"
            "projection: [[1, 2], [3, 4]]\n",
            "3×4",
        ),
    ],
)
def test_bad_calibration_files_name_the_file(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=message) as info:
        CameraCalibration.load(path)
    assert str(path) in str(info.value)
    with pytest.raises(UserError, match="cannot read"):
        CameraCalibration.load(tmp_path / "missing.yaml")


def test_reference_files(tmp_path):
    good = tmp_path / "ref.yaml"
    good.write_text(
        "- {id: 20, x: 0.1, y: 0.2, z: 0.0}\n- {id: 21, x: 0.3, y: 0.2, z: 0.05, size: 0.06}\n"
    )
    refs = load_reference(good, default_size=0.04)
    assert [(m.id, m.size) for m in refs] == [(20, 0.04), (21, 0.06)]
    save_reference(tmp_path / "copy.yaml", refs)
    assert load_reference(tmp_path / "copy.yaml") == refs
    mapping = tmp_path / "map.yaml"
    mapping.write_text("marker_size_m: 0.05\nmarkers:\n  - {id: 1, x: 0, y: 0, z: 0}\n")
    assert load_reference(mapping)[0].size == 0.05
    cases = {
        "- {id: 1, x: 0, y: 0}\n": r"markers\[0\]: missing z",
        "- {id: 1, x: 0, y: 0, z: 0, colour: red}\n": "unknown key",
        "- {id: 1, x: a, y: 0, z: 0}\n": "must be numbers",
        "- {id: 1, x: 0, y: 0, z: 0}\n- {id: 1, x: 1, y: 0, z: 0}\n": "listed twice",
        "{}\n": "expected a list",
    }
    for k, (text, message) in enumerate(cases.items()):
        path = tmp_path / f"bad{k}.yaml"
        path.write_text(text)
        with pytest.raises(UserError, match=message):
            load_reference(path, default_size=0.04)
    with pytest.raises(UserError, match="no marker size"):
        load_reference(good)


def test_a_virtual_camera_without_a_file_needs_a_fit(lab):
    with pytest.raises(UserError, match=r"cameras\[left\]\.calibration: required \(.*no fit"):
        load_calibrations(lab, None)


# --- lens check -----------------------------------------------------------------------------


def _lensed(lab, k1: float) -> tuple[Lab, np.ndarray, list[ReferenceMarker]]:
    """The lab with a barrel lens (k1) on the left camera, and that camera's reference image."""
    lens = lab.model_copy(deep=True)
    camera = lens.cameras[0]
    f = (camera.width / 2) / math.tan(math.radians(camera.fov_deg) / 2)
    camera.intrinsics = Intrinsics(
        fx=f, fy=f, cx=(camera.width - 1) / 2, cy=(camera.height - 1) / 2, dist=[k1, 0, 0, 0, 0]
    )
    layout = reference_layout(lens, camera)
    image = VirtualCamera(camera, lens, seed=5).render_reference(layout)
    return lens, image, _reference(lens, layout)


@pytest.mark.slow
def test_a_lens_without_intrinsics_is_refused(lab):
    lens, image, reference = _lensed(lab, -0.045)
    with pytest.raises(LensError) as info:
        calibrate_image(image, reference, lens.vision, "left")
    message = str(info.value)
    assert "\n" not in message
    assert "camera left: the reference markers show lens distortion" in message
    assert "--charuco" in message and "cameras[left].intrinsics" in message
    assert "--force" in message
    calibration = calibrate_image(image, reference, lens.vision, "left", lens.cameras[0].intrinsics)
    assert calibration.warnings == []  # with the lens's intrinsics it is accepted
    assert abs(calibration.residuals["radial_px_at_corner"]) < 1.0


@pytest.mark.slow
def test_force_keeps_it_with_a_warning_in_the_file(lab, tmp_path):
    lens, image, reference = _lensed(lab, -0.045)
    calibration = calibrate_image(image, reference, lens.vision, "left", force=True)
    assert len(calibration.warnings) == 1 and "lens distortion" in calibration.warnings[0]
    assert calibration.residuals["radial_px_at_corner"] < -10  # barrel: corners pulled in
    calibration.save(tmp_path / "left.yaml")
    loaded = CameraCalibration.load(tmp_path / "left.yaml")
    assert loaded.warnings == calibration.warnings


@pytest.mark.slow
def test_intrinsics_that_miss_the_lens_are_a_warning(lab):
    lens, image, reference = _lensed(lab, -0.045)
    pinhole = lens.cameras[0].intrinsics.model_copy(update={"dist": [0.0] * 5})
    calibration = calibrate_image(image, reference, lens.vision, "left", pinhole)
    assert len(calibration.warnings) == 1
    assert "the configured intrinsics do not fit this lens" in calibration.warnings[0]
    fit = calibration.residuals["all_markers_rms_px"]
    assert fit["with_radial_term"] < 0.5 * fit["plain"]


@pytest.mark.parametrize("sigma", [0.4, 1.5])
def test_no_lens_passes_the_check(lab, layout, sigma):
    image = realistic_cameras(lab, sigma, seed=3)[0].render_reference(layout)
    calibration = calibrate_image(image, _reference(lab, layout), lab.vision, "left")
    assert abs(calibration.residuals["radial_px_at_corner"]) < 1.0
    assert calibration.warnings == []


def test_residuals_per_region_are_in_the_file(tmp_path, calibration):
    regions = calibration.residuals
    assert set(regions["rings"]) == {"inner", "middle", "outer"}
    assert set(regions["quadrants"]) == {"tl", "tr", "bl", "br"}
    corners = sum(r["corners"] for r in regions["rings"].values())
    assert corners == 4 * len(calibration.markers_used)
    assert sum(q["corners"] for q in regions["quadrants"].values()) == corners
    worst = max(r["max_px"] for r in regions["rings"].values() if r["corners"])
    assert worst == pytest.approx(calibration.max_px, abs=1e-3)
    calibration.save(tmp_path / "left.yaml")
    assert CameraCalibration.load(tmp_path / "left.yaml").residuals == regions


# --- corner bias ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("size", "sigma", "low", "high"), [(0.08, 1.0, 0.8, 1.1), (0.04, 1.0, 0.3, 0.6)]
)
@pytest.mark.slow
def test_contour_edge_bias_is_estimated(lab, size, sigma, low, high):
    """On realistic frames the contour corners lie δ inside, δ growing with blur and size."""
    contour = lab.vision.model_copy(update={"corner_refinement": "contour"})
    layout = reference_layout(lab, lab.cameras[0], size_m=size)
    reference = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in layout]
    image = realistic_cameras(lab, sigma, seed=3)[0].render_reference(layout, size_m=size)
    calibration = calibrate_image(image, reference, contour, "left")
    fixed = fit_calibration("left", (1280, 960), MarkerDetector(contour).detect(image), reference)
    print(
        f"{100 * size:.0f} cm references, σ {sigma}: δ̂ {calibration.edge_bias_px:.2f} px, "
        f"rms {fixed.rms_px:.3f} px with 0.5 → {calibration.rms_px:.3f} px"
    )
    assert low <= calibration.edge_bias_px <= high
    if size == 0.08:
        assert calibration.rms_px <= 0.6 * fixed.rms_px


@pytest.mark.parametrize("sigma", [0.4, 1.0])
def test_edges_calibration_rms_is_about_a_tenth_of_a_pixel_on_realistic_frames(lab, layout, sigma):
    """The edges refinement on the sensor model (RGGB, noise, γ 2.2, JPEG 90): rms ≤ 0.25 px,
    sharp or blurred (measured 0.08–0.11; the contour refinement gives 0.32–0.43 here), and
    δ̂ small: the demosaic after the gamma moves the edges out by 0.1–0.2 px."""
    image = realistic_cameras(lab, sigma, seed=3)[0].render_reference(layout)
    calibration = calibrate_image(image, _reference(lab, layout), lab.vision, "left")
    print(f"σ {sigma}: rms {calibration.rms_px:.3f} px, δ̂ {calibration.edge_bias_px:+.2f} px")
    assert calibration.corner_refinement == "edges"
    assert calibration.rms_px <= 0.25
    assert -0.35 <= calibration.edge_bias_px <= 0.05


@pytest.mark.parametrize("size", [0.04, 0.08])
def test_edges_calibration_rms_stays_low_under_heavy_blur(lab, size):
    """σ 1.5 px: 0.10 px with 4 cm references, 0.05 px with 8 cm (contour: 0.54–0.57 px)."""
    layout = reference_layout(lab, lab.cameras[0], size_m=size)
    reference = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in layout]
    image = realistic_cameras(lab, 1.5, seed=3)[0].render_reference(layout, size_m=size)
    calibration = calibrate_image(image, reference, lab.vision, "left")
    print(f"{100 * size:.0f} cm, σ 1.5: rms {calibration.rms_px:.3f} px")
    assert calibration.rms_px <= 0.2


def test_edge_bias_is_in_the_file_and_old_files_load_with_half_a_pixel(tmp_path, calibration):
    path = tmp_path / "left.yaml"
    calibration.save(path)
    data = yaml.safe_load(path.read_text())
    assert data["corner_refinement"]["edge_bias_px"] == pytest.approx(
        calibration.edge_bias_px, abs=1e-4
    )
    assert data["corner_refinement"]["method"] == "edges"
    loaded = CameraCalibration.load(path)
    assert loaded.edge_bias_px == pytest.approx(calibration.edge_bias_px, abs=1e-4)
    assert loaded.corner_refinement == "edges"
    del data["corner_refinement"]
    path.write_text(yaml.safe_dump(data))
    old = CameraCalibration.load(path)  # from before the bias or its method was recorded
    assert (old.edge_bias_px, old.corner_refinement) == (0.5, "contour")
    data["corner_refinement"] = {"edge_bias_px": "wide"}
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(UserError, match=r"corner_refinement\.edge_bias_px must be a number"):
        CameraCalibration.load(path)


def test_the_localizer_applies_a_bias_only_with_the_refinement_that_measured_it(lab, calibration):
    contour = replace(calibration, corner_refinement="contour", edge_bias_px=0.6)
    calibrations = {c.id: replace(contour, camera_id=c.id) for c in lab.cameras}
    with Localizer(lab, calibrations, threads=False) as localizer:  # lab: edges
        assert {d.edge_bias_px for d in localizer.detectors.values()} == {0.0}
    lab_contour = lab.model_copy(deep=True)
    lab_contour.vision.corner_refinement = "contour"
    with Localizer(lab_contour, calibrations, threads=False) as localizer:
        assert {d.edge_bias_px for d in localizer.detectors.values()} == {0.6}


def test_too_few_markers_to_judge_a_lens_are_a_warning_not_a_refusal(lab, layout, reference_image):
    """Four markers near the middle: the radial term is loosely determined, never a lens."""
    centre = np.mean([(x, y) for _, x, y, _ in layout], axis=0)
    by_height: dict[float, list] = {}
    for row in sorted(layout, key=lambda r: math.hypot(r[1] - centre[0], r[2] - centre[1])):
        by_height.setdefault(round(row[3], 3), []).append(row)
    middle = [row for rows in by_height.values() for row in rows[:2]]
    size = lab.robots[0].marker_size_m
    reference = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in middle]
    calibration = calibrate_image(reference_image, reference, lab.vision, "left")
    assert len(calibration.markers_used) == 4
    assert calibration.residuals["radial_px_standard_error"] > 1.0
    assert any("cannot show whether there is a lens" in w for w in calibration.warnings)
