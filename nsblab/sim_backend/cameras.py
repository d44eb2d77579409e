"""Virtual overhead cameras: what the lab's cameras would see of the emulated world.

The camera model (pinhole, optional lens distortion) and the marker convention are
``nsblab.camera_model``'s, shared with the localizer.

Scene and conventions (the localizer must use the same ones)
------------------------------------------------------------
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
- Reference markers for calibration (``render_reference``) are cards like the robots' (default
  side: the first robot's ``marker_size_m``), face at height z, marker centre above (x, y), up
  along floor +y (φ = 90°); a card above the floor stands on a grey block.

Rendering
---------
Every planar item is drawn with the exact plane-to-image homography of its height: textured
cards by ``cv2.warpPerspective`` (bilinear) and flat shapes as projected polygons, on a canvas
supersampled ``SUPERSAMPLE`` times and then area-averaged, so each pixel holds the true coverage
of what it sees (edges are unbiased to a small fraction of a pixel). The static scene (floor,
walls, obstacles) is drawn once; per frame only the regions of the moving items are redrawn,
then the optics (vignetting, Gaussian blur of σ = ``blur_px``) are applied to those regions and
sensor noise (Gaussian, σ = ``noise_std`` grey levels) to the whole frame. With lens distortion
the scene is drawn on an undistorted canvas and the redrawn regions are remapped through the
lens (bilinear) into the frame.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from nsblab.camera_model import CameraGeometry, aruco_dictionary, marker_corners
from nsblab.config.schema import Camera, Lab
from nsblab.errors import UserError
from nsblab.sim_backend.world import World

BODY_HEIGHT_M = 0.03  # top of a Khepera II's body
WALL_HEIGHT_M = 0.05
WALL_THICKNESS_M = 0.02
OBSTACLE_HEIGHT_M = 0.08
QUIET_ZONE_CELLS = 1  # white margin round a robot's marker, in marker cells
REFERENCE_QUIET_ZONE_CELLS = 2  # printed reference cards have room for a wider margin
TEXELS_PER_CELL = 8  # card texture resolution: coarser than the supersampled canvas on purpose
SUPERSAMPLE = 4
FLOOR_TEXEL_M = 0.002
FLOOR_MARGIN_M = 0.8  # floor drawn beyond the arena on every side
REFERENCE_IDS = tuple(range(20, 40))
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


@dataclass(frozen=True)
class Frame:
    """One captured frame: ``image`` is None if the frame was dropped; ``stamp`` is capture time."""

    camera_id: str
    stamp: float
    image: np.ndarray | None
    seq: int = 0
    late: bool = False


@lru_cache(maxsize=256)
def _card_texture(dictionary: str, marker_id: int, quiet_cells: int) -> np.ndarray:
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


def _card_side(dictionary: str, marker_size_m: float, quiet_cells: int) -> float:
    cells = aruco_dictionary(dictionary).markerSize + 2
    return marker_size_m * (cells + 2 * quiet_cells) / cells


def _circle(x: float, y: float, radius: float, n: int = CIRCLE_VERTICES) -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([x + radius * np.cos(angles), y + radius * np.sin(angles)], axis=1)


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def _at_height(xy: np.ndarray, z: float) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), z)])


# --- drawable items -------------------------------------------------------------------------


class _Prism:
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

    def points(self) -> np.ndarray:
        return np.vstack([_at_height(self.footprint, self.z0), _at_height(self.footprint, self.z1)])

    def draw(self, canvas: np.ndarray, to_canvas: _Projector) -> None:
        top = to_canvas(_at_height(self.footprint, self.z1))
        if self.side is not None and self.z1 > self.z0:
            bottom = to_canvas(_at_height(self.footprint, self.z0))
            hull = cv2.convexHull(np.vstack([bottom, top]).astype(np.float32))[:, 0]
            _fill(canvas, hull, self.side)
        _fill(canvas, top, self.top)


class _Card:
    """A horizontal textured square of side ``side_m`` centred at (x, y), face at z, up along φ."""

    def __init__(
        self, texture: np.ndarray, x: float, y: float, z: float, phi: float, side_m: float
    ) -> None:
        self.texture, self.x, self.y, self.z, self.phi, self.side_m = texture, x, y, z, phi, side_m
        self.height = z

    def points(self) -> np.ndarray:
        return marker_corners(self.x, self.y, self.z, self.phi, self.side_m)

    def texture_to_floor(self) -> np.ndarray:
        """3×3 map from texture pixel coordinates (col, row, 1) to floor (x, y, 1) on the card."""
        rows, cols = self.texture.shape[:2]
        up = np.array([math.cos(self.phi), math.sin(self.phi)])
        right = np.array([math.sin(self.phi), -math.cos(self.phi)])
        step_a, step_b = self.side_m / cols, self.side_m / rows
        a0 = 0.5 * step_a - self.side_m / 2  # texel centres: (j + ½) / N of the side
        b0 = self.side_m / 2 - 0.5 * step_b
        origin = np.array([self.x, self.y]) + a0 * right + b0 * up
        return np.array(
            [
                [right[0] * step_a, -up[0] * step_b, origin[0]],
                [right[1] * step_a, -up[1] * step_b, origin[1]],
                [0.0, 0.0, 1.0],
            ]
        )

    def draw(self, canvas: np.ndarray, to_canvas: _Projector) -> None:
        corners = to_canvas(self.points())
        x0, y0 = np.maximum(np.floor(corners.min(axis=0)).astype(int) - 2, 0)
        x1, y1 = np.minimum(
            np.ceil(corners.max(axis=0)).astype(int) + 3, [canvas.shape[1], canvas.shape[0]]
        )
        if x1 <= x0 or y1 <= y0:
            return
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        warp = shift @ to_canvas.homography(self.z) @ self.texture_to_floor()
        patch = canvas[y0:y1, x0:x1].copy()
        cv2.warpPerspective(
            self.texture,
            warp,
            (x1 - x0, y1 - y0),
            dst=patch,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )
        canvas[y0:y1, x0:x1] = patch


def _nonempty(box: tuple[int, int, int, int]) -> bool:
    x0, y0, x1, y1 = box
    return x1 > x0 and y1 > y0


def _fill(canvas: np.ndarray, points: np.ndarray, colour: tuple[int, int, int]) -> None:
    """Fill a convex polygon given in canvas pixels, with 1/16-pixel vertex precision."""
    shift = 4
    pts = np.round(points * (1 << shift)).astype(np.int32)
    cv2.fillConvexPoly(canvas, pts, colour, lineType=cv2.LINE_AA, shift=shift)


class _Projector:
    """Floor → pixels of a region of the camera's canvas (see ``VirtualCamera``), supersampled."""

    def __init__(self, camera: VirtualCamera, x0: int, y0: int, scale: int) -> None:
        offset = (scale - 1) / 2  # canvas pixel p covers image [x0 + p/s − ½, x0 + (p+1)/s − ½]
        self.affine = np.array(
            [[scale, 0.0, offset - scale * x0], [0.0, scale, offset - scale * y0], [0.0, 0.0, 1.0]]
        )
        self.camera = camera

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        return self.camera.canvas_project(xyz) @ self.affine[:2, :2].T + self.affine[:2, 2]

    def homography(self, z: float) -> np.ndarray:
        return self.affine @ self.camera.canvas_homography(z)


# --- the floor ------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def _floor_texture(width_m: float, height_m: float) -> tuple[np.ndarray, np.ndarray]:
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


def _walls(lab: Lab) -> list[_Prism]:
    w, h, d = lab.arena.width_m, lab.arena.height_m, WALL_THICKNESS_M
    boards = [
        _rectangle(-d, -d, w + d, 0.0),
        _rectangle(-d, h, w + d, h + d),
        _rectangle(-d, 0.0, 0.0, h),
        _rectangle(w, 0.0, w + d, h),
    ]
    return [_Prism(b, 0.0, WALL_HEIGHT_M, WALL_TOP, WALL_SIDE) for b in boards]


def _obstacles(lab: Lab) -> list[_Prism]:
    return [
        _Prism(_circle(o.x, o.y, o.radius_m), 0.0, OBSTACLE_HEIGHT_M, OBSTACLE_TOP, OBSTACLE_SIDE)
        for o in lab.arena.obstacles
        if o.radius_m > 0
    ]


class VirtualCamera(CameraGeometry):
    """One overhead camera of the lab, rendering BGR frames of the world (see module docstring)."""

    def __init__(self, camera: Camera, lab: Lab, seed: int | None = None) -> None:
        super().__init__(camera)
        self.lab = lab
        self.dictionary = lab.vision.aruco_dictionary
        self._check_marker_ids(lab)
        entropy = np.random.SeedSequence(seed).entropy
        self._seed = [int(entropy), zlib.crc32(camera.id.encode())]
        self._canvas_origin, self._canvas_size, self._maps = self._canvas_layout()
        self._vignette = self._vignetting_map()
        self._pad = math.ceil(3 * camera.blur_px) + 1
        self._raw = self._static_scene()
        self._static_canvas = self._optics(self._raw, 0, 0)
        self._static = self._to_image(self._static_canvas)
        self._noise = self._noise_fields()

    # --- the canvas -------------------------------------------------------------------------
    #
    # Scenes are drawn on a canvas of undistorted pixels (shifted by an origin so that it holds
    # every pixel a distorted view needs); without lens distortion the canvas is the image.

    def canvas_project(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (N, 3) → canvas pixels."""
        return self.project_ideal(xyz) - self._canvas_origin

    def canvas_homography(self, z: float) -> np.ndarray:
        """Floor plane at height z → canvas pixels."""
        shift = np.array(
            [
                [1.0, 0.0, -self._canvas_origin[0]],
                [0.0, 1.0, -self._canvas_origin[1]],
                [0.0, 0.0, 1.0],
            ]
        )
        return shift @ self.homography(z)

    def _canvas_layout(self) -> tuple[np.ndarray, tuple[int, int], tuple | None]:
        """Canvas origin (undistorted pixel of canvas pixel 0), size, and remap maps (or None)."""
        if self.dist is None:
            return np.zeros(2), (self.width, self.height), None
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        ideal = self.undistort(np.column_stack([u.ravel(), v.ravel()]))  # seen by each pixel
        origin = np.floor(ideal.min(axis=0)) - 2
        size = tuple(int(n) for n in np.ceil(ideal.max(axis=0) - origin) + 3)
        at = (ideal - origin).astype(np.float32).reshape(self.height, self.width, 2)
        maps = cv2.convertMaps(at[..., 0], at[..., 1], cv2.CV_16SC2)
        return origin, size, maps

    def _to_image(
        self, canvas: np.ndarray, box: tuple[int, int, int, int] | None = None
    ) -> np.ndarray:
        """The image (or its box x0, y0, x1, y1) seen through the lens from a canvas."""
        if self._maps is None:
            return canvas
        x0, y0, x1, y1 = (0, 0, self.width, self.height) if box is None else box
        fixed, fraction = self._maps
        return cv2.remap(
            canvas,
            fixed[y0:y1, x0:x1],
            fraction[y0:y1, x0:x1],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def _image_box(self, box: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        """Image box holding every pixel that sees into a canvas box (through the lens)."""
        x0, y0, x1, y1 = box
        edge = np.linspace(0.0, 1.0, 16)
        xs, ys = x0 + edge * (x1 - x0), y0 + edge * (y1 - y0)
        ring = np.vstack(
            [
                np.column_stack([xs, np.full(16, y0)]),
                np.column_stack([xs, np.full(16, y1)]),
                np.column_stack([np.full(16, x0), ys]),
                np.column_stack([np.full(16, x1), ys]),
            ]
        )
        uv = self.distort(ring + self._canvas_origin)
        lo = np.floor(uv.min(axis=0)).astype(int) - 2
        hi = np.ceil(uv.max(axis=0)).astype(int) + 3
        return (max(lo[0], 0), max(lo[1], 0), min(hi[0], self.width), min(hi[1], self.height))

    # --- rendering --------------------------------------------------------------------------

    def render(self, world: World, t: float | None = None) -> np.ndarray:
        """The camera's view of the world as it is now, HxWx3 uint8 BGR.

        ``t`` is the capture time (default ``world.t``); the sensor noise is a function of the
        camera seed and t, so the same world rendered at the same t gives the same image.
        """
        return self._compose(self._world_groups(world), world.t if t is None else t)

    def render_reference(
        self,
        markers: Sequence[tuple[int, float, float, float]],
        size_m: float | None = None,
        t: float = 0.0,
    ) -> np.ndarray:
        """The bare floor with reference markers (id, x, y, z of the face), up along floor +y."""
        size = self.lab.robots[0].marker_size_m if size_m is None else size_m
        side = _card_side(self.dictionary, size, REFERENCE_QUIET_ZONE_CELLS)
        groups = []
        for marker_id, x, y, z in markers:
            texture = _card_texture(self.dictionary, int(marker_id), REFERENCE_QUIET_ZONE_CELLS)
            card = _Card(texture, x, y, z, math.pi / 2, side)
            items: list = [card]
            if z > 0:
                items.insert(0, _Prism(card.points()[:, :2], 0.0, z, BLOCK_SIDE, BLOCK_SIDE))
            groups.append(items)
        return self._compose(groups, t)

    def _world_groups(self, world: World) -> list[list]:
        """Drawable items of the moving scene, grouped per object: each robot, the target."""
        groups: list[list] = []
        for robot, (x, y, theta) in zip(world.robots, world.poses, strict=True):
            top = min(BODY_HEIGHT_M, robot.marker_height_m)
            cue = _circle(
                x + 0.82 * robot.body_radius_m * math.cos(theta),
                y + 0.82 * robot.body_radius_m * math.sin(theta),
                0.14 * robot.body_radius_m,
                24,
            )
            groups.append(
                [
                    _Prism(_circle(x, y, robot.body_radius_m), 0.0, top, BODY_TOP, BODY_SIDE),
                    _Prism(cue, top, top, HEADING_CUE),
                    _Card(
                        _card_texture(self.dictionary, robot.marker_id, QUIET_ZONE_CELLS),
                        x,
                        y,
                        robot.marker_height_m,
                        theta + robot.yaw_offset_rad,
                        _card_side(self.dictionary, robot.marker_size_m, QUIET_ZONE_CELLS),
                    ),
                ]
            )
        tx, ty = world.target.position
        groups.append(
            [
                _Prism(
                    _circle(tx, ty, world.target.radius_m),
                    0.0,
                    self.lab.target.height_m,
                    TARGET_TOP,
                    TARGET_SIDE,
                )
            ]
        )
        return groups

    def _compose(self, groups: Iterable[list], t: float) -> np.ndarray:
        """Static frame + each cluster of moving items redrawn in its region + sensor noise."""
        frame = self._static.copy()
        canvas = frame if self._maps is None else self._static_canvas.copy()
        obstacles = _obstacles(self.lab)
        redrawn = []
        for (x0, y0, x1, y1), inner, items in self._clusters(groups):
            if not _nonempty(inner):
                continue  # the items' blur margin reaches into the image, the items do not
            items += [o for o in obstacles if self._overlaps(o, (x0, y0, x1, y1))]
            region = self._draw_region(items, x0, y0, x1, y1)
            ix0, iy0, ix1, iy1 = inner
            canvas[iy0:iy1, ix0:ix1] = region[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
            redrawn.append(inner)
        if self._maps is not None:  # through the lens, once the canvas is complete
            for bx0, by0, bx1, by1 in filter(_nonempty, map(self._image_box, redrawn)):
                frame[by0:by1, bx0:bx1] = self._to_image(canvas, (bx0, by0, bx1, by1))
        self._add_noise(frame, t)
        return frame

    def _draw_region(self, items: list, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Items drawn over the raw static scene of a region, supersampled, then the optics."""
        s = SUPERSAMPLE
        canvas = cv2.resize(
            self._raw[y0:y1, x0:x1], None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST
        )
        to_canvas = _Projector(self, x0, y0, s)
        for item in sorted(items, key=lambda i: i.height):
            item.draw(canvas, to_canvas)
        region = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return self._optics(region, x0, y0)

    def _clusters(self, groups: Iterable[list]):
        """Merge groups whose padded image boxes overlap; yield (padded box, inner box, items).

        Boxes are (x0, y0, x1, y1), clipped to the image; the inner box (the padded box less the
        blur margin) is what gets written, so every written pixel saw all it blurs over.
        """
        pad = self._pad
        boxes: list[list] = []
        for items in groups:
            uv = self.canvas_project(np.vstack([i.points() for i in items]))
            x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1 - pad
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2 + pad
            width, height = self._canvas_size
            if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
                continue
            boxes.append([x0, y0, x1, y1, list(items)])
        merged = True
        while merged:
            merged = False
            for a in range(len(boxes)):
                for b in range(a + 1, len(boxes)):
                    p, q = boxes[a], boxes[b]
                    if p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]:
                        boxes[a] = [
                            min(p[0], q[0]),
                            min(p[1], q[1]),
                            max(p[2], q[2]),
                            max(p[3], q[3]),
                            p[4] + q[4],
                        ]
                        del boxes[b]
                        merged = True
                        break
                if merged:
                    break
        for x0, y0, x1, y1, items in boxes:
            yield (
                self._clip(x0, y0, x1, y1),
                self._clip(x0 + pad, y0 + pad, x1 - pad, y1 - pad),
                items,
            )

    def _clip(self, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        width, height = self._canvas_size
        return (max(x0, 0), max(y0, 0), min(x1, width), min(y1, height))

    def _overlaps(self, item: _Prism, box: tuple[int, int, int, int]) -> bool:
        uv = self.canvas_project(item.points())
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        return bool(lo[0] < box[2] and hi[0] > box[0] and lo[1] < box[3] and hi[1] > box[1])

    # --- the static scene and the optics ----------------------------------------------------

    def _static_scene(self) -> np.ndarray:
        """Floor, walls and obstacles without optics (drawn once)."""
        texture, to_floor = _floor_texture(self.lab.arena.width_m, self.lab.arena.height_m)
        image = cv2.warpPerspective(
            texture,
            self.canvas_homography(0.0) @ to_floor,
            self._canvas_size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=LAB_FLOOR,
        )
        identity = _Projector(self, 0, 0, 1)
        for item in sorted(_walls(self.lab) + _obstacles(self.lab), key=lambda i: i.height):
            item.draw(image, identity)
        return image

    def _vignetting_map(self) -> np.ndarray:
        """Canvas gain 1 − v ρ², ρ: distance from the principal point over the half-diagonal."""
        width, height = self._canvas_size
        cx, cy = self.K[:2, 2] - self._canvas_origin
        u = (np.arange(width) - cx) / (self.width / 2)
        v = (np.arange(height) - cy) / (self.height / 2)
        rho2 = (u[None, :] ** 2 + v[:, None] ** 2) / 2
        return (1.0 - self.camera.vignetting * rho2).astype(np.float32)[..., None]

    def _optics(self, region: np.ndarray, x0: int, y0: int) -> np.ndarray:
        """Vignetting then lens blur of an image region whose top-left pixel is (x0, y0)."""
        h, w = region.shape[:2]
        gain = self._vignette[y0 : y0 + h, x0 : x0 + w]
        out = np.clip(region * gain + 0.5, 0, 255).astype(np.uint8)
        sigma = self.camera.blur_px
        if sigma > 0:
            k = 2 * math.ceil(3 * sigma) + 1
            out = cv2.GaussianBlur(out, (k, k), sigma)
        return out

    def _noise_fields(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Positive and negative parts of a Gaussian noise field a little larger than the frame."""
        if self.camera.noise_std <= 0:
            return None
        rng = np.random.default_rng([*self._seed, 0])
        shape = (self.height + 64, self.width + 64, 3)
        noise = np.rint(rng.standard_normal(shape, dtype=np.float32) * self.camera.noise_std)
        noise = np.clip(noise, -255, 255)
        return np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8)

    def _add_noise(self, frame: np.ndarray, t: float) -> None:
        """Add a window of the noise field at an offset drawn from (seed, t), saturating."""
        if self._noise is None:
            return
        rng = np.random.default_rng([*self._seed, round(abs(t) * 1000000.0) % (1 << 62)])
        dy, dx = rng.integers(0, 64, 2)
        window = np.s_[dy : dy + self.height, dx : dx + self.width]
        cv2.add(frame, self._noise[0][window], dst=frame)
        cv2.subtract(frame, self._noise[1][window], dst=frame)

    def _check_marker_ids(self, lab: Lab) -> None:
        size = aruco_dictionary(self.dictionary).bytesList.shape[0]
        for robot in lab.robots:
            if robot.marker_id >= size:
                raise UserError(
                    f"robots[{robot.id}].marker_id: {robot.marker_id} is not in "
                    f"{self.dictionary} (ids 0..{size - 1})"
                )


class VirtualCameraRig:
    """All virtual cameras of a lab (those with a mount), capturing at their periods.

    ``frames(world)`` is called as the world advances. A camera captures when its next capture
    time has come — once per call, showing the world as it is, stamped with ``world.t`` (periods
    skipped by a caller that steps too coarsely are lost, as on a busy camera). With probability
    ``drop_frame`` a capture is lost (a Frame with image None, so the loss is visible) and with
    probability ``late_frame`` it is held back and delivered on a later call, between ½ and 1½
    periods after its capture, still with its true capture stamp.
    """

    def __init__(self, lab: Lab, seed: int | None = None) -> None:
        mounted = [c for c in lab.cameras if c.mount is not None]
        if not mounted:
            raise UserError("cameras: no camera has a mount, so there is nothing to simulate")
        streams = np.random.SeedSequence(seed).spawn(len(mounted) + 1)
        self.cameras = [
            VirtualCamera(c, lab, seed=int(s.generate_state(1)[0]))
            for c, s in zip(mounted, streams, strict=False)
        ]
        self._rng = np.random.default_rng(streams[-1])
        self._next: list[float | None] = [None] * len(mounted)
        self._seq = [0] * len(mounted)
        self._late: list[tuple[float, Frame]] = []  # (delivery time, frame)

    def camera(self, camera_id: str) -> VirtualCamera:
        for cam in self.cameras:
            if cam.camera.id == camera_id:
                return cam
        raise KeyError(f"no virtual camera {camera_id!r}")

    def frames(self, world: World) -> list[Frame]:
        """Frames captured or delivered by now, in capture order."""
        now = world.t
        out = [frame for due, frame in self._late if due <= now + 1e-9]
        self._late = [(due, frame) for due, frame in self._late if due > now + 1e-9]
        for k, cam in enumerate(self.cameras):
            if not self._due(k, now):
                continue
            config = cam.camera
            self._seq[k] += 1
            if self._rng.random() < config.drop_frame:
                out.append(Frame(config.id, now, None, self._seq[k]))
                continue
            late = self._rng.random() < config.late_frame
            frame = Frame(config.id, now, cam.render(world, now), self._seq[k], late)
            if late:
                self._late.append((now + self._rng.uniform(0.5, 1.5) * config.period_s, frame))
            else:
                out.append(frame)
        return sorted(out, key=lambda f: (f.stamp, f.camera_id))

    def _due(self, k: int, now: float) -> bool:
        """Whether camera k captures at ``now``; advances its capture clock if so."""
        period = self.cameras[k].camera.period_s
        if self._next[k] is None:
            self._next[k] = now
        if now + 1e-9 < self._next[k]:
            return False
        skipped = math.floor((now - self._next[k]) / period + 1e-9)
        self._next[k] += (skipped + 1) * period
        return True


# --- calibration layout ---------------------------------------------------------------------


def reference_layout(
    lab: Lab,
    camera: Camera,
    ids: Sequence[int] = REFERENCE_IDS,
    heights: Sequence[float] | None = None,
    size_m: float | None = None,
    margin_px: float = 12.0,
    wall_gap_m: float = 0.06,
) -> list[tuple[int, float, float, float]]:
    """Reference markers for calibrating one camera: (id, x, y, z) on a grid over its view.

    The grid covers the part of the arena the camera sees fully (every card inside the image
    by ``margin_px``; centres ``wall_gap_m`` from the walls, whose edges would pull the corner
    refinement), with about square cells, one marker per id. Heights alternate in a
    checkerboard between the values of ``heights`` (default: the floor and the first robot's
    marker height), so both a per-plane homography and a full projective fit are possible.
    """
    cam = CameraGeometry(camera)
    robot = lab.robots[0]
    heights = (0.0, robot.marker_height_m) if heights is None else tuple(heights)
    size = robot.marker_size_m if size_m is None else size_m
    side = _card_side(lab.vision.aruco_dictionary, size, REFERENCE_QUIET_ZONE_CELLS)
    half = side / 2 + 0.005  # the card and a little room

    def fits(xy: np.ndarray) -> np.ndarray:
        """Whether a card centred at each (x, y) is fully in view at every height."""
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
        pts = (xy[:, None, None, :] + corners[None, None, :, :]).repeat(len(heights), axis=1)
        z = np.broadcast_to(np.array(heights)[None, :, None, None], (*pts.shape[:-1], 1))
        ok = cam.in_view(np.concatenate([pts, z], axis=-1).reshape(-1, 3), margin_px)
        return ok.reshape(len(xy), -1).all(axis=1)

    grid = np.stack(
        np.meshgrid(
            np.arange(wall_gap_m, lab.arena.width_m - wall_gap_m + 1e-9, 0.01),
            np.arange(wall_gap_m, lab.arena.height_m - wall_gap_m + 1e-9, 0.01),
        ),
        axis=-1,
    ).reshape(-1, 2)
    ok = grid[fits(grid)]
    if len(ok) == 0:
        raise UserError(f"cameras[{camera.id}]: no room for a reference marker in its view")
    (x0, y0), (x1, y1) = np.min(ok, axis=0), np.max(ok, axis=0)
    n = len(ids)
    aspect = max(x1 - x0, 1e-6) / max(y1 - y0, 1e-6)
    cols = max(1, min(n, round(math.sqrt(n * aspect))))
    rows = max(1, n // cols)
    layout = []
    for j, y in enumerate(np.linspace(y0, y1, rows) if rows > 1 else [(y0 + y1) / 2]):
        for i, x in enumerate(np.linspace(x0, x1, cols) if cols > 1 else [(x0 + x1) / 2]):
            if fits(np.array([[x, y]]))[0]:
                z = heights[(i + j) % len(heights)]
                layout.append((int(ids[len(layout)]), float(x), float(y), float(z)))
    return layout
