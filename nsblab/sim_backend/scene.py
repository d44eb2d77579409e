"""The emulated lab's scene as the virtual cameras draw it: sizes, colours and drawable items.

The scene
---------
- A robot is a dark grey cylinder of ``body_radius_m`` and height ``BODY_HEIGHT_M`` (3 cm, a
  Khepera II) centred on its wheel-axle centre C, with a red dot at the front rim of its top as a
  heading cue for people.
- It wears its ArUco marker (placed and turned as ``nsblab.camera_model`` says) printed on a
  white card with a quiet zone of one marker cell (a sixth of the side for 4×4 markers) all
  round (reference cards: two cells).
- The target is a yellow disc of ``target.radius_m`` with its top at ``target.height_m``.
- The arena is a light mat of ``arena.width_m × arena.height_m`` from the origin, fenced by white
  boards (``WALL_HEIGHT_M`` high, ``WALL_THICKNESS_M`` thick) just outside it; obstacles are
  cylinders ``OBSTACLE_HEIGHT_M`` high.
- Reference markers for calibration (``VirtualCamera.render_reference``, placed by
  ``layout.reference_layout``) are cards like the robots' (default side: the first robot's
  ``marker_size_m``), face at height z, marker centre above (x, y), up along floor +y
  (φ = 90°); a card above the floor stands on a grey block.

Drawable items have ``points()`` (floor points that bound them, for the renderer's regions),
``key()`` (what their drawing depends on: a renderer reuses the drawing of an unchanged one), a
``height`` (items are drawn from low to high), ``draw(canvas, to_canvas)`` and
``cover(mask, to_canvas, value)`` (its silhouette in a one-channel mask); ``to_canvas`` is the
renderer's floor → canvas-pixel projection (``ToCanvas``). A scene object as one exposure sees
it is an ``Exposure``: its items at a few instants and its image travel.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol

import cv2
import numpy as np

from nsblab.camera_model import (
    REFERENCE_QUIET_ZONE_CELLS,
    aruco_dictionary,
    card_side,
    marker_corners,
)
from nsblab.config.schema import Lab, Robot

BODY_HEIGHT_M = 0.03  # top of a Khepera II's body
WALL_HEIGHT_M = 0.05
WALL_THICKNESS_M = 0.02
OBSTACLE_HEIGHT_M = 0.08
TEXELS_PER_CELL = 8  # card texture resolution: coarser than the supersampled canvas on purpose
FLOOR_TEXEL_M = 0.002
FLOOR_MARGIN_M = 0.8  # floor drawn beyond the arena on every side
CIRCLE_VERTICES = 96

# Colours (BGR).
MAT = (172, 176, 178)
LAB_FLOOR = (96, 100, 104)
WALL_TOP = (222, 224, 222)
WALL_SIDE = (150, 152, 150)
BODY_SIDE = (38, 38, 40)
BODY_TOP = (78, 78, 80)
HEADING_CUE = (40, 40, 200)
CARD_WHITE = 236
MARKER_BLACK = 22
TARGET_TOP = (24, 205, 232)  # HSV ≈ (27, 229, 232): inside the default target range
TARGET_SIDE = (16, 150, 170)
OBSTACLE_TOP = (70, 70, 150)
OBSTACLE_SIDE = (45, 45, 100)
BLOCK_SIDE = (128, 128, 128)


class ToCanvas(Protocol):
    """Floor → pixels of the canvas being drawn on: points (N, 3) and the plane at height z."""

    def __call__(self, xyz: np.ndarray) -> np.ndarray: ...

    def homography(self, z: float) -> np.ndarray: ...


@lru_cache(maxsize=256)
def card_texture(dictionary: str, marker_id: int, quiet_cells: int) -> np.ndarray:
    """A white card with the marker and a quiet zone, BGR, TEXELS_PER_CELL texels per cell."""
    aruco = aruco_dictionary(dictionary)
    cells = aruco.markerSize + 2
    marker = cv2.aruco.generateImageMarker(aruco, marker_id, cells * TEXELS_PER_CELL)
    marker = np.where(marker > 127, CARD_WHITE, MARKER_BLACK).astype(np.uint8)
    quiet = quiet_cells * TEXELS_PER_CELL
    card = cv2.copyMakeBorder(
        marker, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=CARD_WHITE
    )
    return cv2.cvtColor(card, cv2.COLOR_GRAY2BGR)


def circle(x: float, y: float, radius: float, n: int = CIRCLE_VERTICES) -> np.ndarray:
    return _unit_circle(n) * radius + np.array([x, y])


@lru_cache(maxsize=8)
def _unit_circle(n: int) -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


# --- drawable items -------------------------------------------------------------------------


class Prism:
    """A vertical prism over a floor polygon, from z0 to z1: its sides, then its top face."""

    def __init__(
        self,
        footprint: np.ndarray,
        z0: float,
        z1: float,
        top: tuple[int, int, int],
        side: tuple[int, int, int] | None = None,
    ) -> None:
        self.footprint, self.z0, self.z1, self.top, self.side = footprint, z0, z1, top, side
        self.height = z1
        n = len(footprint)  # bottom then top, filled in place (built per robot per frame)
        self._points = np.empty((2 * n, 3))
        self._points[:n, :2] = footprint
        self._points[n:, :2] = footprint
        self._points[:n, 2] = z0
        self._points[n:, 2] = z1
        self._hull_on: tuple[object, np.ndarray] | None = None  # (to_canvas, hull): draw, cover

    def points(self) -> np.ndarray:
        return self._points

    def key(self) -> tuple:
        """What the prism's drawing depends on (equal keys: the same drawing)."""
        return (self.footprint.tobytes(), self.z0, self.z1, self.top, self.side)

    def draw(self, canvas: np.ndarray, to_canvas: ToCanvas) -> None:
        seen = to_canvas(self._points)  # the bottom's then the top's (one projection)
        if self.side is not None and self.z1 > self.z0:
            fill(canvas, self._hull(seen, to_canvas), self.side)
        fill(canvas, seen[len(self.footprint) :], self.top)

    def cover(self, mask: np.ndarray, to_canvas: ToCanvas, value: int) -> None:
        seen = to_canvas(self._points)
        top = seen[len(self.footprint) :]
        fill(mask, self._hull(seen, to_canvas) if self.z1 > self.z0 else top, value)

    def _hull(self, seen: np.ndarray, to_canvas: ToCanvas) -> np.ndarray:
        """The image of the prism's sides and top: the hull of its bottom's and top's images
        ``seen`` (kept for the canvas it was last drawn on: a region draws, then covers)."""
        if self._hull_on is not None and self._hull_on[0] is to_canvas:
            return self._hull_on[1]
        hull = cv2.convexHull(seen.astype(np.float32))[:, 0]
        self._hull_on = (to_canvas, hull)
        return hull


class Card:
    """A horizontal textured square of side ``side_m`` centred at (x, y), face at z, up along φ."""

    def __init__(
        self, texture: np.ndarray, x: float, y: float, z: float, phi: float, side_m: float
    ) -> None:
        self.texture, self.x, self.y, self.z, self.phi, self.side_m = texture, x, y, z, phi, side_m
        self.height = z
        self._corners = marker_corners(x, y, z, phi, side_m)

    def points(self) -> np.ndarray:
        return self._corners

    def key(self) -> tuple:
        """What the card's drawing depends on; the texture by identity (whoever keeps keys
        keeps the card, so that no other texture takes its id)."""
        return (id(self.texture), self.x, self.y, self.z, self.phi, self.side_m)

    def texture_to_floor(self) -> np.ndarray:
        """3×3 map from texture pixel coordinates (col, row, 1) to floor (x, y, 1) on the card."""
        rows, cols = self.texture.shape[:2]
        c, s = math.cos(self.phi), math.sin(self.phi)  # up (c, s), right (s, −c): in floats
        step_a, step_b = self.side_m / cols, self.side_m / rows
        a0 = 0.5 * step_a - self.side_m / 2  # texel centres: (j + ½) / N of the side
        b0 = self.side_m / 2 - 0.5 * step_b
        return np.array(
            [
                [s * step_a, -c * step_b, self.x + a0 * s + b0 * c],
                [-c * step_a, -s * step_b, self.y + a0 * -c + b0 * s],
                [0.0, 0.0, 1.0],
            ]
        )

    def draw(self, canvas: np.ndarray, to_canvas: ToCanvas) -> None:
        corners = to_canvas(self.points())
        (lx, ly), (hx, hy) = corners.min(axis=0).tolist(), corners.max(axis=0).tolist()
        x0, y0 = max(math.floor(lx) - 2, 0), max(math.floor(ly) - 2, 0)
        x1, y1 = min(math.ceil(hx) + 3, canvas.shape[1]), min(math.ceil(hy) + 3, canvas.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        warp = to_canvas.homography(self.z) @ self.texture_to_floor()
        warp[:2] -= np.array([[x0], [y0]]) * warp[2]  # to the box's pixels (a shift)
        # Warped with its edge texels repeated and copied inside its outline (the canvas
        # pixels whose centres it covers): a transparent border costs 3× as much.
        face = cv2.warpPerspective(
            self.texture, warp, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, **_edge(self.texture)
        )
        if face.ndim < canvas.ndim:  # a grey texture, warped at a third of the cost
            face = cv2.cvtColor(face, cv2.COLOR_GRAY2BGR)
        inside = np.zeros(face.shape[:2], np.uint8)
        fill(inside, corners - [x0, y0], 255, antialiased=False)
        cv2.copyTo(face, inside, canvas[y0:y1, x0:x1])

    def cover(self, mask: np.ndarray, to_canvas: ToCanvas, value: int) -> None:
        fill(mask, to_canvas(self.points()), value)


@dataclass(frozen=True)
class Exposure:
    """A scene object as one exposure sees it: its items at M instants (the middles of M equal
    parts of the exposure, drawn in turn) and ``smear``, its image travel (canvas px, x and y)
    during each part, over which each drawing is smeared (zero for a still object)."""

    instants: list[list]
    smear: tuple[float, float] = (0.0, 0.0)

    def key(self) -> tuple:
        """What the exposure's drawing depends on (see the items' ``key``)."""
        return (self.smear, tuple(tuple(i.key() for i in items) for items in self.instants))

    def restaged(self, item: Callable[[object], object]) -> Exposure:
        """The same exposure with each item replaced by ``item(item)``."""
        return Exposure([[item(i) for i in items] for items in self.instants], self.smear)


_EDGES: dict[int, tuple[np.ndarray, dict]] = {}  # id → (texture, its border): a few textures


def _edge(texture: np.ndarray) -> dict:
    """The warp's border for a texture: its edge texels repeated. A uniform edge (a marker's
    border or quiet zone) repeated is a constant, which OpenCV warps with ~1.5× cheaper."""
    known = _EDGES.get(id(texture))
    if known is not None and known[0] is texture:
        return known[1]
    if len(_EDGES) > 256:  # blank cards are new textures each frame
        _EDGES.clear()
    _EDGES[id(texture)] = (texture, _border(texture))
    return _EDGES[id(texture)][1]


def _border(texture: np.ndarray) -> dict:
    ring = np.concatenate([texture[0], texture[-1], texture[:, 0], texture[:, -1]])
    if (ring == ring[0]).all():
        return {"borderMode": cv2.BORDER_CONSTANT, "borderValue": ring[0].tolist()}
    return {"borderMode": cv2.BORDER_REPLICATE}


def nonempty(box: tuple[int, int, int, int]) -> bool:
    x0, y0, x1, y1 = box
    return x1 > x0 and y1 > y0


def fill(
    canvas: np.ndarray,
    points: np.ndarray,
    colour: tuple[int, int, int] | int,
    antialiased: bool = True,
) -> None:
    """Fill a convex polygon given in canvas pixels, with 1/16-pixel vertex precision."""
    shift = 4
    pts = np.round(points * (1 << shift)).astype(np.int32)
    line = cv2.LINE_AA if antialiased else cv2.LINE_8
    cv2.fillConvexPoly(canvas, pts, colour, lineType=line, shift=shift)


# --- the floor ------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def floor_texture(width_m: float, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The lab floor as a map (rows go down = −y): a mottled mat on a darker floor.

    Returns the texture and its 3×3 map from texel coordinates (col, row, 1) to floor (x, y, 1).
    The floor is the same for every camera (a fixed seed), as it is one physical floor.
    """
    rng = np.random.default_rng(20240607)
    x_min, y_max = -FLOOR_MARGIN_M, height_m + FLOOR_MARGIN_M
    cols = math.ceil((width_m + 2 * FLOOR_MARGIN_M) / FLOOR_TEXEL_M)
    rows = math.ceil((height_m + 2 * FLOOR_MARGIN_M) / FLOOR_TEXEL_M)
    xs = x_min + (np.arange(cols) + 0.5) * FLOOR_TEXEL_M
    ys = y_max - (np.arange(rows) + 0.5) * FLOOR_TEXEL_M
    inside = ((xs >= 0) & (xs <= width_m))[None, :] & ((ys >= 0) & (ys <= height_m))[:, None]
    base = np.where(inside[..., None], np.array(MAT, np.float32), np.array(LAB_FLOOR, np.float32))
    coarse = rng.normal(0.0, 1.0, (rows // 40 + 2, cols // 40 + 2)).astype(np.float32)
    mottle = cv2.resize(coarse, (cols, rows), interpolation=cv2.INTER_CUBIC)
    grain = rng.standard_normal((rows, cols), dtype=np.float32)
    shade = 3.0 * mottle + 3.0 * cv2.GaussianBlur(grain, (0, 0), 1.0)
    texture = cv2.convertScaleAbs(base + shade[..., None])  # all positive: round, saturate
    to_floor = np.array(
        [
            [FLOOR_TEXEL_M, 0.0, x_min + 0.5 * FLOOR_TEXEL_M],
            [0.0, -FLOOR_TEXEL_M, y_max - 0.5 * FLOOR_TEXEL_M],
            [0.0, 0.0, 1.0],
        ]
    )
    return texture, to_floor


def walls(lab: Lab) -> list[Prism]:
    w, h, d = lab.arena.width_m, lab.arena.height_m, WALL_THICKNESS_M
    boards = [
        rectangle(-d, -d, w + d, 0.0),
        rectangle(-d, h, w + d, h + d),
        rectangle(-d, 0.0, 0.0, h),
        rectangle(w, 0.0, w + d, h),
    ]
    return [Prism(b, 0.0, WALL_HEIGHT_M, WALL_TOP, WALL_SIDE) for b in boards]


def obstacles(lab: Lab) -> list[Prism]:
    return [
        Prism(circle(o.x, o.y, o.radius_m), 0.0, OBSTACLE_HEIGHT_M, OBSTACLE_TOP, OBSTACLE_SIDE)
        for o in lab.arena.obstacles
        if o.radius_m > 0
    ]


# --- staging: what a person in the lab would set up for a test ------------------------------

CardTexture = Callable[[int, int], np.ndarray]  # (marker id, quiet-zone cells) → card texture


@dataclass(frozen=True)
class RefPlacement:
    """A reference card laid out in the arena: marker id, centre (x, y), face height z, side."""

    id: int
    x: float
    y: float
    z: float
    size_m: float


@dataclass(frozen=True)
class Staging:
    """The hardware steps staged on the emulated lab (``sim/scene``); the default is a clean lab.

    ``references`` are cards placed for calibration, ``covered`` robots wear a blank card (their
    marker hidden), ``robots_visible=False`` lifts every robot out of view; cameras in ``dark``
    deliver near-black frames (lens cap, lights off) and those in ``silent`` deliver none.
    """

    references: tuple[RefPlacement, ...] = ()
    covered: frozenset[int] = frozenset()
    robots_visible: bool = True
    dark: frozenset[str] = frozenset()
    silent: frozenset[str] = frozenset()

    def restage(
        self,
        groups: list[Exposure],
        robots: Sequence[Robot],
        dictionary: str,
        texture: CardTexture,
    ) -> list[Exposure]:
        """A camera's drawable objects staged: one per robot (in ``robots`` order), then the
        rest; ``texture`` draws the cards."""
        robot_groups, rest = groups[: len(robots)], groups[len(robots) :]
        if not self.robots_visible:
            robot_groups = []
        else:
            robot_groups = [
                exposure.restaged(blank) if r.id in self.covered else exposure
                for r, exposure in zip(robots, robot_groups, strict=True)
            ]
        return robot_groups + rest + reference_groups(self.references, dictionary, texture)


def blank(item: object) -> object:
    """A card with its marker covered (same white card, no marker); other items unchanged."""
    if not isinstance(item, Card):
        return item
    texture = np.full_like(item.texture, CARD_WHITE)
    return Card(texture, item.x, item.y, item.z, item.phi, item.side_m)


def reference_groups(
    references: Sequence[RefPlacement], dictionary: str, texture: CardTexture
) -> list[Exposure]:
    """Reference cards (up along floor +y), each on a grey block when its face is above floor.

    Each is one still object.
    """
    groups = []
    for ref in references:
        side = card_side(dictionary, ref.size_m, REFERENCE_QUIET_ZONE_CELLS)
        card = Card(
            texture(ref.id, REFERENCE_QUIET_ZONE_CELLS), ref.x, ref.y, ref.z, math.pi / 2, side
        )
        items: list = [card]
        if ref.z > 0:
            items.insert(0, Prism(card.points()[:, :2], 0.0, ref.z, BLOCK_SIDE, BLOCK_SIDE))
        groups.append(Exposure([items]))
    return groups


DARK_GAIN = 0.02  # a capped lens or a dark room still leaks a little light
DARK_NOISE_LEVELS = 5  # sensor noise left in a dark frame: 0..4 grey levels, std √2


def darken(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a camera with its lens capped delivers instead of ``image``.

    The sensor noise is uniform over ``DARK_NOISE_LEVELS`` grey levels, drawn per 4×4 block
    and kept in 8 bits: per pixel in float64 it took 0.23 s a frame, which halved the rate of
    every camera of the emulator (they share one loop).
    """
    h, w = image.shape[:2]
    blocks = rng.integers(0, DARK_NOISE_LEVELS, ((h + 3) // 4, (w + 3) // 4), dtype=np.uint8)
    noise = cv2.resize(blocks, (w, h), interpolation=cv2.INTER_NEAREST)
    if image.ndim == 3:
        noise = cv2.merge([noise] * image.shape[2])
    return cv2.add(cv2.convertScaleAbs(image, alpha=DARK_GAIN), noise)
