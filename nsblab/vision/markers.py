"""``nsblab markers``: print-ready marker cards, the reference layout and its REF file.

``nsblab markers --config LAB --out DIR [--paper a4|letter] [--dpi 300] [--grid CxR]
[--block-height M]`` writes

- ``robots.pdf``/``.png``: every robot's card, ``references.pdf``/``-N.png``: the reference
  cards, ``layout.pdf``/``.png``: where each reference goes (not to scale);
- ``references.yaml``: the REF file of the printed layout (``load_reference`` reads it);
- ``sheets.json``: where every marker's black square sits on each page (mm from the page's
  top-left corner, y down), for checking a print or a scan.

True scale
----------
A page is one matplotlib figure of the paper's size whose single axes spans it in mm (y down),
so 1 axes unit is 1 mm on paper: the PDF is vector, the PNG is the same figure rasterised at
``dpi`` (a side of s mm is s/25.4·dpi px; the DPI is stored in the PNG's pHYs chunk). Every page
has a 100 mm ruler and says how to print it (100 %, no "fit to page").

Cards
-----
As ``nsblab.camera_model`` says: the marker's n+2 cells (black border included) span
``marker_size_m``, a white quiet zone of ``QUIET_ZONE_CELLS`` (robots) or
``REFERENCE_QUIET_ZONE_CELLS`` (references) cells surrounds it, and the dashed cut line is the
card's edge. The arrow above a card marks the marker's top edge (corner 0 → 1): for a robot it
points along φ = θ + yaw_offset_rad, for a reference along floor +y.

References
----------
Ids from ``REFERENCE_FIRST_ID`` up that no robot wears (``reference_ids``), on a grid over the
whole arena from the wall gap to the opposite wall gap (``arena_layout``), face heights
alternating floor / block in a checkerboard so both planes are seen by every camera.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import string
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from nsblab.camera_model import (
    QUIET_ZONE_CELLS,
    REFERENCE_FIRST_ID,
    REFERENCE_QUIET_ZONE_CELLS,
    CameraGeometry,
    aruco_dictionary,
    card_side,
)
from nsblab.config.loader import load_config
from nsblab.config.schema import Lab
from nsblab.errors import UserError
from nsblab.vision.reference import ReferenceMarker

MM_PER_INCH = 25.4
PAPERS = {"a4": (210.0, 297.0), "letter": (215.9, 279.4)}  # mm
MARGIN_MM = 12.0  # covers most printers' unprintable band
GAP_X_MM, GAP_Y_MM = 8.0, 16.0  # between cards: room for the label below and the arrow above
TITLE_MM = 10.0
RULER_MM = 30.0  # kept free at the bottom of a page for the ruler and the print note
RULER_LENGTH_MM = 100
DPI_RANGE = (72, 1200)
MIN_SEEN = 8  # fewer references in a camera's view make a weak calibration


@dataclass(frozen=True)
class CardSpec:
    """One card to print: marker id and side (m), quiet zone (cells), two label lines."""

    marker_id: int
    size_m: float
    quiet_cells: int
    label: tuple[str, str]
    arrow: str = ""


@dataclass(frozen=True)
class Placed:
    """A marker's black square as printed: page mm from the top-left corner, y down."""

    marker_id: int
    x_mm: float
    y_mm: float
    size_mm: float


# --- the reference set ------------------------------------------------------------------------


def reference_ids(lab: Lab, n: int, hint: str = "") -> list[int]:
    """The first n ids from REFERENCE_FIRST_ID up that no robot's marker uses."""
    name = lab.vision.aruco_dictionary
    size = aruco_dictionary(name).bytesList.shape[0]
    robots = {r.marker_id for r in lab.robots}
    ids = [i for i in range(REFERENCE_FIRST_ID, size) if i not in robots][:n]
    if len(ids) < n:
        clash = sorted(robots)
        raise UserError(
            f"{name} has ids 0..{size - 1}: {n} reference ids from {REFERENCE_FIRST_ID} clash "
            f"with or pass the robots' ({_ranges(clash)}); use {hint or 'a smaller --grid'} "
            f"or vision.aruco_dictionary {_bigger(name)}"
        )
    return ids


def arena_layout(
    lab: Lab,
    cols: int = 6,
    rows: int = 5,
    heights: Sequence[float] | None = None,
    gap_m: float = 0.08,
) -> list[ReferenceMarker]:
    """A cols × rows grid of references over the whole arena, heights in a checkerboard.

    Centres run from ``gap_m`` off one wall to ``gap_m`` off the opposite one; faces alternate
    between ``heights`` (default: the floor and the first robot's marker height); φ = 90°, the
    side is the first robot's marker size.
    """
    robot = lab.robots[0]
    heights = (0.0, robot.marker_height_m) if heights is None else tuple(heights)
    ids = reference_ids(lab, cols * rows, hint=f"--grid {smaller_grid(lab, cols, rows)}")
    xs = (
        np.linspace(gap_m, lab.arena.width_m - gap_m, cols) if cols > 1 else [lab.arena.width_m / 2]
    )
    ys = (
        np.linspace(gap_m, lab.arena.height_m - gap_m, rows)
        if rows > 1
        else [lab.arena.height_m / 2]
    )
    cells = itertools.product(enumerate(ys), enumerate(xs))
    return [
        ReferenceMarker(
            ids[k],
            round(float(x), 4),
            round(float(y), 4),
            heights[(i + j) % len(heights)],
            robot.marker_size_m,
        )
        for k, ((j, y), (i, x)) in enumerate(cells)
    ]


def smaller_grid(lab: Lab, cols: int, rows: int) -> str:
    """The largest grid, shrinking columns and rows in turn, whose ids the dictionary holds."""
    size = aruco_dictionary(lab.vision.aruco_dictionary).bytesList.shape[0]
    robots = {r.marker_id for r in lab.robots}
    free = sum(1 for i in range(REFERENCE_FIRST_ID, size) if i not in robots)
    while cols * rows > free and cols * rows > 1:
        if cols >= rows:
            cols -= 1
        else:
            rows -= 1
    return f"{cols}x{rows}"


def grid_name(lab: Lab, marker: ReferenceMarker, cols: int, rows: int, gap_m: float) -> str:
    """``C3``: the column letter (along x, from A) and row number (along y, from 1)."""
    pitch_x = (lab.arena.width_m - 2 * gap_m) / max(cols - 1, 1)
    pitch_y = (lab.arena.height_m - 2 * gap_m) / max(rows - 1, 1)
    col = round((marker.x - gap_m) / pitch_x) if cols > 1 else 0
    row = round((marker.y - gap_m) / pitch_y) if rows > 1 else 0
    return f"{string.ascii_uppercase[col % 26]}{row + 1}"


def coverage(
    lab: Lab, layout: Sequence[ReferenceMarker], margin_px: float = 4.0
) -> dict[str, tuple[int, int]]:
    """Per mounted camera: (references fully in view, how many of those are above the floor)."""
    out = {}
    for camera in lab.cameras:
        if camera.mount is None:
            continue
        geometry = CameraGeometry(camera)
        seen = [m for m in layout if _card_in_view(lab, geometry, m, margin_px)]
        out[camera.id] = (len(seen), sum(1 for m in seen if m.z > 0))
    return out


def _card_in_view(lab: Lab, geometry: CameraGeometry, m: ReferenceMarker, margin: float) -> bool:
    half = card_side(lab.vision.aruco_dictionary, m.size, REFERENCE_QUIET_ZONE_CELLS) / 2
    corners = np.array(
        [[m.x + dx * half, m.y + dy * half, m.z] for dx in (-1, 1) for dy in (-1, 1)]
    )
    return bool(geometry.in_view(corners, margin).all())


def coverage_lines(cover: dict[str, tuple[int, int]]) -> list[str]:
    lines = []
    for camera_id, (seen, on_blocks) in cover.items():
        line = f"camera {camera_id}: {seen} references fully in view, {on_blocks} on blocks"
        if seen < MIN_SEEN or on_blocks in (0, seen):
            line += f" (warning: a good calibration wants ≥ {MIN_SEEN} at both heights)"
        lines.append(line)
    return lines


def reference_yaml(layout: Sequence[ReferenceMarker]) -> str:
    """The REF file of a layout, in the mapping form ``load_reference`` reads."""
    size = layout[0].size
    rows = [
        {"id": m.id, "x": m.x, "y": m.y, "z": m.z}
        | ({} if math.isclose(m.size, size) else {"size": m.size})
        for m in layout
    ]
    body = yaml.safe_dump({"marker_size_m": size, "markers": rows}, sort_keys=False)
    return (
        "# nsblab markers: reference layout, x y of each marker centre and face height z, in "
        "metres from the arena origin. Measure and correct.\n" + body
    )


# --- cards ------------------------------------------------------------------------------------


def robot_cards(lab: Lab) -> list[CardSpec]:
    dictionary = lab.vision.aruco_dictionary
    cards = []
    for robot in lab.robots:
        turn = math.degrees(robot.yaw_offset_rad)
        front = "arrow = robot front" if turn == 0 else f"arrow = robot front turned {turn:+.1f}°"
        cards.append(
            CardSpec(
                robot.marker_id,
                robot.marker_size_m,
                QUIET_ZONE_CELLS,
                (
                    f"robot {robot.id} · marker id {robot.marker_id} · {dictionary}",
                    f"{robot.marker_size_m * 1000:.1f} mm · {front}",
                ),
                "front",
            )
        )
    return cards


def reference_cards(
    lab: Lab, layout: Sequence[ReferenceMarker], cols: int, rows: int, gap_m: float
) -> list[CardSpec]:
    cards = []
    for m in layout:
        where = f"on a block, face {m.z * 1000:.0f} mm up" if m.z > 0 else "on the floor"
        cards.append(
            CardSpec(
                m.id,
                m.size,
                REFERENCE_QUIET_ZONE_CELLS,
                (
                    f"ref {m.id} · {grid_name(lab, m, cols, rows, gap_m)} · "
                    f"x {m.x:.3f} y {m.y:.3f} m",
                    f"{where} · {m.size * 1000:.1f} mm",
                ),
                "+y",
            )
        )
    return cards


def check_cards_fit(lab: Lab, paper: str) -> None:
    """UserError naming the robot whose marker is not in the dictionary, or whose card (or the
    reference card) cannot fit the page."""
    width, height = PAPERS[paper]
    room_w, room_h = width - 2 * MARGIN_MM, height - 2 * MARGIN_MM
    dictionary = lab.vision.aruco_dictionary
    size = aruco_dictionary(dictionary).bytesList.shape[0]
    for k, robot in enumerate(lab.robots):
        if robot.marker_id >= size:
            raise UserError(
                f"robots[{k}].marker_id: {robot.marker_id} is not in {dictionary} "
                f"(ids 0..{size - 1})"
            )
    cards = [(k, r.marker_size_m, QUIET_ZONE_CELLS, "card") for k, r in enumerate(lab.robots)]
    cards.append((0, lab.robots[0].marker_size_m, REFERENCE_QUIET_ZONE_CELLS, "reference card"))
    for k, size_m, quiet, what in cards:
        side_mm = card_side(dictionary, size_m, quiet) * 1000
        if side_mm > room_w or side_mm + TITLE_MM + GAP_Y_MM + RULER_MM > room_h:
            raise UserError(
                f"robots[{k}].marker_size_m: a {size_m:.3f} m marker makes a "
                f"{side_mm / 1000:.3f} m {what} (quiet zone included), too big for the "
                f"{room_w:.0f} × {room_h:.0f} mm printable area of {_paper_name(paper)}; "
                "use --paper letter, a smaller marker or print elsewhere"
            )


def marker_bits(dictionary: str, marker_id: int) -> np.ndarray:
    """(n+2)² cells, 1 = black, the black border included: what ``marker_size_m`` spans."""
    aruco = aruco_dictionary(dictionary)
    cells = aruco.markerSize + 2
    return (cv2.aruco.generateImageMarker(aruco, marker_id, cells) < 128).astype(np.uint8)


def black_runs(bits: np.ndarray, x0: float, y0: float, cell: float) -> list[np.ndarray]:
    """The black cells merged per row into runs, as rectangles in page mm (no seams in print)."""
    polygons = []
    for r, row in enumerate(bits):
        padded = np.concatenate([[0], row, [0]])
        edges = np.flatnonzero(np.diff(padded))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            xa, xb, ya, yb = x0 + start * cell, x0 + stop * cell, y0 + r * cell, y0 + (r + 1) * cell
            polygons.append(np.array([[xa, ya], [xb, ya], [xb, yb], [xa, yb]]))
    return polygons


# --- pages ------------------------------------------------------------------------------------


def new_page(paper: str) -> tuple[Figure, object]:
    """A figure of the paper's size with one axes in page mm, y down."""
    width, height = PAPERS[paper]
    figure = Figure(figsize=(width / MM_PER_INCH, height / MM_PER_INCH))
    axes = figure.add_axes((0, 0, 1, 1))
    axes.set_xlim(0, width)
    axes.set_ylim(height, 0)
    axes.axis("off")
    return figure, axes


def card_pages(
    cards: Sequence[CardSpec], dictionary: str, paper: str, title: str, dpi: int
) -> list[tuple[Figure, list[Placed]]]:
    """Cards laid out row by row, as many pages as needed; each with a ruler and print note."""
    width, height = PAPERS[paper]
    cells = aruco_dictionary(dictionary).markerSize + 2
    side = max(c.size_m * 1000 * (cells + 2 * c.quiet_cells) / cells for c in cards)
    pitch_x, pitch_y = side + GAP_X_MM, side + GAP_Y_MM
    cols = max(1, int((width - 2 * MARGIN_MM + GAP_X_MM) // pitch_x))
    rows = max(1, int((height - 2 * MARGIN_MM - TITLE_MM - RULER_MM + GAP_Y_MM) // pitch_y))
    per_page = cols * rows
    chunks = [cards[k : k + per_page] for k in range(0, len(cards), per_page)]
    pages = []
    for number, chunk in enumerate(chunks, start=1):
        figure, axes = new_page(paper)
        placed, black = [], []
        for k, card in enumerate(chunk):
            row, col = divmod(k, cols)
            x0 = MARGIN_MM + col * pitch_x
            y0 = MARGIN_MM + TITLE_MM + row * pitch_y
            placed.append(draw_card(axes, card, cells, x0, y0, black, dictionary))
        axes.add_collection(PolyCollection(black, facecolors="black", edgecolors="none"))
        heading = title if len(chunks) == 1 else f"{title} — page {number} of {len(chunks)}"
        axes.text(MARGIN_MM, MARGIN_MM, heading, fontsize=9, va="top", weight="bold")
        sizes = sorted({round(c.size_m * 1000, 1) for c in chunk})
        draw_ruler(axes, paper, dpi, " / ".join(f"{s:.1f}" for s in sizes))
        pages.append((figure, placed))
    return pages


def draw_card(
    axes, card: CardSpec, cells: int, x0: float, y0: float, black: list, dictionary: str
) -> Placed:
    """One card at (x0, y0) mm: cut line, marker cells (into ``black``), arrow and label."""
    size_mm = card.size_m * 1000
    cell = size_mm / cells
    side = size_mm + 2 * card.quiet_cells * cell
    axes.add_patch(Rectangle((x0, y0), side, side, fill=False, lw=0.3, ls=(0, (2, 2)), ec="0.55"))
    mx0, my0 = x0 + card.quiet_cells * cell, y0 + card.quiet_cells * cell
    black += black_runs(marker_bits(dictionary, card.marker_id), mx0, my0, cell)
    middle = x0 + side / 2
    axes.annotate(
        "", (middle, y0 - 6.0), (middle, y0 - 1.0), arrowprops={"arrowstyle": "->", "lw": 0.6}
    )
    axes.text(middle + 1.5, y0 - 4.0, card.arrow, fontsize=5, va="center")
    axes.text(x0, y0 + side + 1.5, "\n".join(card.label), fontsize=5, va="top", linespacing=1.3)
    return Placed(card.marker_id, mx0, my0, size_mm)


def draw_ruler(axes, paper: str, dpi: int, squares: str) -> None:
    """A 100 mm ruler (mm ticks, cm labels) and the print note, at the bottom of the page."""
    _, height = PAPERS[paper]
    x0, y0 = MARGIN_MM, height - MARGIN_MM - RULER_MM + 12.0
    ticks = [[(x0, y0), (x0 + RULER_LENGTH_MM, y0)]]
    for mm in range(RULER_LENGTH_MM + 1):
        length = 4.0 if mm % 10 == 0 else 2.5 if mm % 5 == 0 else 1.5
        ticks.append([(x0 + mm, y0), (x0 + mm, y0 - length)])
        if mm % 10 == 0:
            axes.text(x0 + mm, y0 + 1.0, str(mm // 10), fontsize=5, ha="center", va="top")
    axes.add_collection(LineCollection(ticks, colors="black", linewidths=0.25))
    axes.text(x0 + RULER_LENGTH_MM + 2, y0 + 1.0, "cm", fontsize=5, va="top")
    note = (
        "Print at 100 % (actual size, no 'fit to page'). This ruler must measure 100.0 mm; "
        f"each black square {squares} mm.\nScale 1:1, {_paper_name(paper)}, PNG {dpi} DPI."
    )
    axes.text(x0, y0 + 6.0, note, fontsize=6, va="top", linespacing=1.4)


def layout_page(
    lab: Lab, layout: Sequence[ReferenceMarker], paper: str, cols: int, rows: int, gap_m: float
) -> Figure:
    """Where each reference card goes in the arena (not to scale: the page is a map)."""
    width, height = PAPERS[paper]
    figure, axes = new_page(paper)
    room_w, room_h = width - 2 * MARGIN_MM, height - 2 * MARGIN_MM - 40.0
    scale = min(room_w / lab.arena.width_m, room_h / lab.arena.height_m)  # mm of page per m
    ox, oy = MARGIN_MM, MARGIN_MM + 20.0 + lab.arena.height_m * scale  # the arena origin

    def page(x: float, y: float) -> tuple[float, float]:
        return ox + x * scale, oy - y * scale

    axes.add_patch(
        Rectangle(
            page(0, lab.arena.height_m),
            lab.arena.width_m * scale,
            lab.arena.height_m * scale,
            fill=False,
            lw=0.8,
        )
    )
    side = card_side(lab.vision.aruco_dictionary, layout[0].size, REFERENCE_QUIET_ZONE_CELLS)
    for m in layout:
        x, y = page(m.x - side / 2, m.y + side / 2)
        shade = "0.75" if m.z > 0 else "white"
        axes.add_patch(Rectangle((x, y), side * scale, side * scale, fc=shade, ec="black", lw=0.4))
        cx, cy = page(m.x, m.y)
        name = grid_name(lab, m, cols, rows, gap_m)
        axes.text(cx, cy, f"{m.id}\n{name}", fontsize=5, ha="center", va="center")
        below = cy + side * scale / 2 + 1.0
        axes.text(cx, below, f"{m.x:.3f}, {m.y:.3f}", fontsize=4, ha="center", va="top")
    axes.text(*page(0, 0), "origin (0, 0)", fontsize=6, va="top")
    axes.annotate("", page(0.25, 0), page(0, 0), arrowprops={"arrowstyle": "->", "lw": 0.8})
    axes.annotate("", page(0, 0.25), page(0, 0), arrowprops={"arrowstyle": "->", "lw": 0.8})
    axes.text(*page(0.26, 0), "x", fontsize=7, va="center")
    axes.text(*page(0, 0.27), "y", fontsize=7, ha="center")
    axes.text(
        MARGIN_MM,
        MARGIN_MM,
        f"{lab.lab}: reference layout, {lab.arena.width_m} × {lab.arena.height_m} m arena — "
        "NOT TO SCALE",
        fontsize=9,
        va="top",
        weight="bold",
    )
    legend = (
        "Each card's label gives its centre x, y (m from the origin) and its grid cell; grey "
        "squares stand on a block, white ones lie on the floor.\nEvery card's arrow (+y) points "
        "along the arena's y axis. Measure each centre (±1 mm) and each face height (±0.5 mm) "
        "and correct references.yaml."
    )
    axes.text(MARGIN_MM, oy + 10.0, legend, fontsize=6, va="top", linespacing=1.4)
    return figure


# --- writing ----------------------------------------------------------------------------------


def write_pages(
    pages: Sequence[tuple[Figure, list[Placed]]], out: Path, stem: str, paper: str, dpi: int
) -> list[dict]:
    """One PDF of all pages and a PNG per page (``stem.png`` or ``stem-N.png``); the manifest."""
    for stale in [out / f"{stem}.png", *out.glob(f"{stem}-*.png")]:
        stale.unlink(missing_ok=True)  # pages of an earlier, longer print
    with PdfPages(out / f"{stem}.pdf") as pdf:
        for figure, _ in pages:
            pdf.savefig(figure)
    manifest = []
    for number, (figure, placed) in enumerate(pages, start=1):
        png = f"{stem}.png" if len(pages) == 1 else f"{stem}-{number}.png"
        FigureCanvasAgg(figure).print_figure(str(out / png), dpi=dpi)
        manifest.append(
            {
                "sheet": stem,
                "page": number,
                "pdf": f"{stem}.pdf",
                "png": png,
                "markers": [
                    {"id": p.marker_id, "x_mm": p.x_mm, "y_mm": p.y_mm, "size_mm": p.size_mm}
                    for p in placed
                ],
            }
        )
    return manifest


def write_sheets(
    lab: Lab,
    out: Path,
    paper: str = "a4",
    dpi: int = 300,
    grid: tuple[int, int] = (6, 5),
    block_height_m: float | None = None,
    gap_m: float = 0.08,
) -> list[str]:
    """Every file of ``nsblab markers`` into ``out``; the lines to print."""
    check_options(paper, dpi)
    check_cards_fit(lab, paper)
    cols, rows = grid
    heights = None if block_height_m is None else (0.0, block_height_m)
    layout = arena_layout(lab, cols, rows, heights, gap_m)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from None
    dictionary = lab.vision.aruco_dictionary
    robots = card_pages(robot_cards(lab), dictionary, paper, f"{lab.lab}: robot marker cards", dpi)
    refs = card_pages(
        reference_cards(lab, layout, cols, rows, gap_m),
        dictionary,
        paper,
        f"{lab.lab}: reference cards for calibration",
        dpi,
    )
    manifest = write_pages(robots, out, "robots", paper, dpi)
    manifest += write_pages(refs, out, "references", paper, dpi)
    write_pages(
        [(layout_page(lab, layout, paper, cols, rows, gap_m), [])], out, "layout", paper, dpi
    )
    (out / "references.yaml").write_text(reference_yaml(layout), encoding="utf-8")
    width, height = PAPERS[paper]
    sheets = {"paper": paper, "page_mm": [width, height], "dpi": dpi, "pages": manifest}
    (out / "sheets.json").write_text(json.dumps(sheets, indent=1) + "\n", encoding="utf-8")
    lines = [
        f"{out / 'robots.pdf'} (+ png): {len(lab.robots)} robot cards on {len(robots)} page(s)",
        f"{out / 'references.pdf'} (+ png): {len(layout)} reference cards on {len(refs)} page(s)",
        f"{out / 'layout.pdf'} (+ png): where the references go (not to scale)",
        f"{out / 'references.yaml'}: the REF file of that layout (measure and correct)",
        f"{out / 'sheets.json'}: marker squares per page, mm",
        f"print at 100 % on {_paper_name(paper)}; PNG at {dpi} DPI",
    ]
    return lines + coverage_lines(coverage(lab, layout))


def check_options(paper: str, dpi: int) -> None:
    if paper not in PAPERS:
        raise UserError(f"--paper {paper!r}: unknown paper (known: {', '.join(PAPERS)})")
    low, high = DPI_RANGE
    if not low <= dpi <= high:
        raise UserError(f"--dpi {dpi}: outside {low}..{high}")


def parse_grid(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not sep or not cols.isdigit() or not rows.isdigit() or min(int(cols), int(rows)) < 1:
        raise UserError(f"--grid {text!r}: expected COLUMNSxROWS, e.g. 6x5")
    return int(cols), int(rows)


def _paper_name(paper: str) -> str:
    return {"a4": "A4", "letter": "Letter"}.get(paper, paper)


def _ranges(ids: Sequence[int]) -> str:
    """``1..6, 9``: consecutive runs of sorted ids."""
    parts = []
    for _, run in itertools.groupby(enumerate(ids), key=lambda p: p[1] - p[0]):
        values = [v for _, v in run]
        parts.append(str(values[0]) if len(values) == 1 else f"{values[0]}..{values[-1]}")
    return ", ".join(parts) or "none"


def _bigger(name: str) -> str:
    """The same family with more ids, e.g. DICT_4X4_100 for DICT_4X4_50."""
    family, _, count = name.rpartition("_")
    bigger = {"50": "100", "100": "250", "250": "1000"}.get(count)
    return f"{family}_{bigger}" if bigger else "with more ids"


# --- the command ------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    markers = subparsers.add_parser(
        "markers",
        help="print-ready marker cards, the reference layout and its REF file",
        description="Write print-ready sheets at true scale (PDF, and PNG at --dpi): every "
        "robot's marker card, reference cards for calibration (ids that cannot clash with the "
        "robots'), a map of where the references go, and references.yaml, the REF file of "
        "that layout for nsblab calibrate. Print at 100 % and check the ruler.",
    )
    markers.add_argument("--config", required=True, help="lab file or built-in name")
    markers.add_argument("--out", required=True, type=Path, help="folder to write the sheets to")
    markers.add_argument("--paper", default="a4", help="a4 (default) or letter")
    markers.add_argument("--dpi", type=int, default=300, help="PNG resolution (default 300)")
    markers.add_argument(
        "--grid", default="6x5", help="references across x and along y (default 6x5)"
    )
    markers.add_argument(
        "--block-height",
        type=float,
        help="face height of the cards on blocks, m (default: the first robot's marker height)",
    )
    markers.set_defaults(func=run_markers)


def run_markers(args: argparse.Namespace) -> int:
    lab = load_config(args.config)
    if args.block_height is not None and not 0 < args.block_height < 1:
        raise UserError(f"--block-height {args.block_height}: expected metres in (0, 1)")
    lines = write_sheets(
        lab, args.out, args.paper.lower(), args.dpi, parse_grid(args.grid), args.block_height
    )
    print("\n".join(lines))
    return 0
