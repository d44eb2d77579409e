"""``nsblab markers``: the printed cards read back at true scale, the reference set and layout."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from PIL import Image

from nsblab.cli import main
from nsblab.config import load_config, resolve_config_path
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.vision.detect import MarkerDetector
from nsblab.vision.fitting import calibrate_image
from nsblab.vision.markers import (
    MM_PER_INCH,
    arena_layout,
    card_pages,
    coverage,
    reference_ids,
    robot_cards,
    write_pages,
)
from nsblab.vision.reference import load_reference

pytestmark = pytest.mark.slow  # real processes, image sheets or wall-clock waits

DPI = 300


@pytest.fixture(scope="module")
def lab():
    return load_config("paper")


@pytest.fixture(scope="module")
def printed(tmp_path_factory) -> tuple[Path, list[str]]:
    """``nsblab markers`` on the paper lab at 300 DPI: the folder and the lines it printed."""
    out = tmp_path_factory.mktemp("sheets")
    lines = io.StringIO()
    with contextlib.redirect_stdout(lines):
        assert main(["markers", "--config", "paper", "--out", str(out), "--dpi", str(DPI)]) == 0
    return out, lines.getvalue().splitlines()


@pytest.fixture(scope="module")
def sheets(printed) -> Path:
    return printed[0]


def detected(lab, path: Path) -> dict[int, np.ndarray]:
    """Marker corners (4, 2) by id, as the localizer's detector finds them in a page image."""
    image = cv2.imread(str(path))
    return {d.marker_id: d.corners for d in MarkerDetector(lab.vision).detect(image)}


def check_page(lab, folder: Path, page: dict, dpi: int, side_tol_px: float, tl_tol_px: float):
    """Every marker of a page found, its sides at true scale and where sheets.json says."""
    found = detected(lab, folder / page["png"])
    px_per_mm = dpi / MM_PER_INCH
    assert set(found) == {m["id"] for m in page["markers"]}, page["png"]
    for m in page["markers"]:
        corners = found[m["id"]]
        sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        np.testing.assert_allclose(sides, m["size_mm"] * px_per_mm, atol=side_tol_px)
        # Page mm → pixel edges; pixel centres sit at integers, hence −½.
        top_left = np.array([m["x_mm"], m["y_mm"]]) * px_per_mm - 0.5
        assert np.linalg.norm(corners[0] - top_left) < tl_tol_px, (page["png"], m["id"])


def test_sheet_png_detected_back_at_true_scale(lab, sheets):
    manifest = json.loads((sheets / "sheets.json").read_text())
    assert manifest["dpi"] == DPI and manifest["page_mm"] == [210.0, 297.0]
    ids = [m["id"] for page in manifest["pages"] for m in page["markers"]]
    robot_ids = [r.marker_id for r in lab.robots]
    assert sorted(ids) == sorted(robot_ids + reference_ids(lab, 30))
    for page in manifest["pages"]:
        # 0.1 mm at 300 DPI is 1.18 px.
        check_page(lab, sheets, page, DPI, side_tol_px=0.1 / MM_PER_INCH * DPI, tl_tol_px=2.0)
        image = Image.open(sheets / page["png"])
        assert image.info["dpi"] == pytest.approx((DPI, DPI), abs=0.01)
        width, height = image.size
        assert width == pytest.approx(210 / MM_PER_INCH * DPI, abs=1)
        assert height == pytest.approx(297 / MM_PER_INCH * DPI, abs=1)
    assert {p["sheet"] for p in manifest["pages"]} == {"robots", "references"}
    assert len([p for p in manifest["pages"] if p["sheet"] == "references"]) == 5
    for name in ("robots.pdf", "references.pdf", "layout.pdf", "layout.png"):
        assert (sheets / name).stat().st_size > 1000, name


@pytest.mark.parametrize("dpi", [150, 600])
def test_sheet_at_150_and_600_dpi_scales(lab, tmp_path, dpi):
    pages = card_pages(robot_cards(lab), lab.vision.aruco_dictionary, "a4", "robots", dpi)
    manifest = write_pages(pages, tmp_path, "robots", "a4", dpi)
    check_page(
        lab, tmp_path, manifest[0], dpi, side_tol_px=0.1 / MM_PER_INCH * dpi + 0.5, tl_tol_px=2.0
    )


def page_boxes(pdf: Path) -> list[tuple[float, float]]:
    boxes = re.findall(rb"/MediaBox \[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", pdf.read_bytes())
    return [(float(w), float(h)) for w, h in boxes]


@pytest.mark.parametrize(("paper", "points"), [("a4", (595.3, 841.9)), ("letter", (612, 792))])
def test_pdf_pages_are_a4_and_letter(lab, tmp_path, paper, points):
    pages = card_pages(robot_cards(lab), lab.vision.aruco_dictionary, paper, "robots", 72)
    write_pages(pages, tmp_path, "robots", paper, 72)
    boxes = page_boxes(tmp_path / "robots.pdf")
    assert boxes and all(box == pytest.approx(points, abs=0.1) for box in boxes)


def test_reference_ids_never_clash_with_robots(lab):
    robots = [lab.robots[0].model_copy(update={"marker_id": 21}), *lab.robots[1:]]
    lab = lab.model_copy(update={"robots": robots})
    ids = reference_ids(lab, 29)
    assert ids == [20, *range(22, 50)]
    with pytest.raises(UserError, match=r"the robots' \(2\.\.6, 21\)"):
        reference_ids(lab, 30)


def test_dictionary_exhausted_is_one_line(lab):
    with pytest.raises(UserError) as err:
        arena_layout(lab, cols=6, rows=6)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith("DICT_4X4_50 has ids 0..49: 36 reference ids from 20")
    assert "DICT_4X4_100" in message and "--grid" in message


def lab_file(folder: Path, edit) -> Path:
    """The paper lab's file, edited by ``edit(data)``, written to ``folder``."""
    data = yaml.safe_load(resolve_config_path("paper").read_text(encoding="utf-8"))
    path = folder / "lab.yaml"
    path.write_text(yaml.safe_dump(edit(data)))
    return path


def one_line_error(capsys, *argv: str) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def test_unknown_dictionary_one_line(tmp_path, capsys):
    def unknown(data):
        data.setdefault("vision", {})["aruco_dictionary"] = "DICT_9X9"
        return data

    path = lab_file(tmp_path, unknown)
    err = one_line_error(capsys, "markers", "--config", str(path), "--out", str(tmp_path / "o"))
    assert "vision.aruco_dictionary: unknown dictionary 'DICT_9X9'" in err


def test_marker_too_big_for_the_page_one_line(tmp_path, capsys):
    def big(data):
        data["robots"][1]["marker_size_m"] = 0.2
        return data

    path = lab_file(tmp_path, big)
    err = one_line_error(capsys, "markers", "--config", str(path), "--out", str(tmp_path / "o"))
    assert "robots[1].marker_size_m: a 0.200 m marker makes a 0.267 m card" in err
    assert "186 × 273 mm printable area of A4" in err
    assert not (tmp_path / "o").exists()


def test_marker_outside_the_dictionary_one_line(tmp_path, capsys):
    def outside(data):
        data["robots"][2]["marker_id"] = 60
        return data

    path = lab_file(tmp_path, outside)
    err = one_line_error(capsys, "markers", "--config", str(path), "--out", str(tmp_path / "o"))
    assert "robots[2].marker_id: 60 is not in DICT_4X4_50 (ids 0..49)" in err


def test_command_lists_its_files_and_each_camera_coverage(printed):
    folder, lines = printed
    assert lines[0] == f"{folder / 'robots.pdf'} (+ png): 6 robot cards on 1 page(s)"
    assert lines[1].endswith("30 reference cards on 5 page(s)")
    assert lines[-2:] == [
        "camera left: 20 references fully in view, 10 on blocks",
        "camera right: 20 references fully in view, 10 on blocks",
    ]
    pngs = sorted(p.name for p in folder.glob("*.png"))
    assert pngs == ["layout.png", *(f"references-{k}.png" for k in range(1, 6)), "robots.png"]


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--paper", "a3"], "--paper 'a3': unknown paper"),
        (["--dpi", "2400"], "--dpi 2400: outside 72..1200"),
        (["--grid", "6by5"], "--grid '6by5': expected COLUMNSxROWS"),
    ],
)
def test_bad_options_are_one_line(tmp_path, capsys, args, expect):
    err = one_line_error(capsys, "markers", "--config", "paper", "--out", str(tmp_path), *args)
    assert expect in err


def test_reference_yaml_loads_and_matches_layout(lab, sheets):
    layout = arena_layout(lab)
    loaded = load_reference(sheets / "references.yaml")
    assert loaded == layout
    assert len(layout) == 30 and {m.z for m in layout} == {0.0, lab.robots[0].marker_height_m}
    xs, ys = sorted({m.x for m in layout}), sorted({m.y for m in layout})
    assert (xs[0], xs[-1], ys[0], ys[-1]) == (0.08, 1.52, 0.08, 1.42)
    assert xs[1] - xs[0] == pytest.approx(0.288) and ys[1] - ys[0] == pytest.approx(0.335)


def test_layout_covers_each_paper_camera(lab):
    cover = coverage(lab, arena_layout(lab))
    assert set(cover) == {c.id for c in lab.cameras}
    for seen, on_blocks in cover.values():
        assert seen >= 8 and 0 < on_blocks < seen


def test_printed_layout_calibrates_each_virtual_camera(lab):
    layout = arena_layout(lab)
    for camera in lab.cameras:
        image = VirtualCamera(camera, lab, seed=3).render_reference(
            [(m.id, m.x, m.y, m.z) for m in layout]
        )
        cal = calibrate_image(image, layout, lab.vision, camera.id)
        assert cal.outliers == [] and len(cal.markers_used) >= 8, camera.id
        assert cal.rms_px < 1.0 and cal.rms_mm < 2.0, camera.id
        heights = {m.z for m in layout if m.id in cal.markers_used}
        assert heights == {0.0, lab.robots[0].marker_height_m}, camera.id
