"""Virtual overhead cameras: what the lab's cameras would see of the emulated world.

The camera model (pinhole, optional lens distortion) and the marker convention are
``nsblab.camera_model``'s, shared with the localizer; what is drawn (robots, cards, target,
arena, reference cards) is ``nsblab.sim_backend.scene``.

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

With a sensor model (``Camera.sensor``, see ``nsblab.sim_backend.sensor``) the renderer works in
linear light: the supersampled canvas is linearised before it is area-averaged (a pixel's
coverage averages light, not display values), vignetting, blur and the lens act on linear light,
the frame is kept as the sensor's linear mosaic, and the sensor adds shot and read noise, the
gamma and the demosaic, then ``render`` round-trips the camera's JPEG.

Motion blur: a moving object is drawn once, at the middle of the exposure [t − T, t] (its pose
extrapolated along its arc from the wheel speeds; the target along its velocity), and smeared in
linear light along its image travel d (px) over the exposure. With α its coverage and P its
light (premultiplied: the area average of the linear canvas times its supersampled silhouette
mask), the pixel seen is P + (1 − α)·S (S: the static scene behind it); smeared,

    K∗P + (1 − K∗α)·S,     K = the line of length |d| along d, normalised (``line_kernel``),

which is exact for a translation: the exposure averages the object's shifted images over
shifts uniform along d. Turning is not a translation: an object whose outline turns by r px
(|ω|·radius·T in the image) over the exposure is drawn at M = clip(⌈r / 0.5 px⌉, 1, 8) instants,
the middles of M equal parts, each smeared by its part's travel d/M, and the drawings averaged.
At the wheel speeds 0.15 / 0.13 m/s a robot turns 0.38 rad/s: its rim moves 0.2 px over 16 ms
(one instant); spinning at ±0.15 m/s (5.7 rad/s) it moves 2.5 px (five instants). A moving object
is smeared over what lies behind it in the static scene, also where a taller still item hides
part of it (the smear of a few px then crosses that item's outline).
With a rolling shutter each moving object is drawn as it is when the row of its centre is read,
t + row/H · rolling_shutter_s; the stamp stays the readout start.
"""

from __future__ import annotations

import itertools
import math
import zlib
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from nsblab import jpeg_tiles
from nsblab.camera_model import QUIET_ZONE_CELLS, CameraGeometry, aruco_dictionary, card_side
from nsblab.config.schema import Camera, Lab, Robot
from nsblab.errors import UserError
from nsblab.sim_backend.scene import (
    BODY_HEIGHT_M,
    BODY_SIDE,
    BODY_TOP,
    HEADING_CUE,
    LAB_FLOOR,
    TARGET_SIDE,
    TARGET_TOP,
    Card,
    Exposure,
    Prism,
    RefPlacement,
    Staging,
    card_texture,
    circle,
    floor_texture,
    nonempty,
    obstacles,
    reference_groups,
    walls,
)
from nsblab.sim_backend.sensor import LINEAR_LEVELS, SensorStage
from nsblab.sim_backend.world import World

SUPERSAMPLE = 4
# Motion blur: translation is smeared exactly; turning is drawn at one instant per this much
# travel of the object's rim (each instant costs a redraw of the region).
TURN_STEP_PX = 0.5
MAX_INSTANTS = 8
SMEAR_SAMPLES_PER_PX = 16  # the line kernel's time steps per px of travel
TEXEL_SPLIT = 4


class _Projector:
    """Floor → pixels of a region of the camera's canvas (see ``VirtualCamera``), supersampled.

    Each array of points is projected once (items draw and then cover with the same arrays).
    """

    def __init__(self, camera: VirtualCamera, x0: int, y0: int, scale: int) -> None:
        offset = (scale - 1) / 2  # canvas pixel p covers image [x0 + p/s − ½, x0 + (p+1)/s − ½]
        self.affine = np.array(
            [[scale, 0.0, offset - scale * x0], [0.0, scale, offset - scale * y0], [0.0, 0.0, 1.0]]
        )
        self.camera = camera
        self._projected: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id → (points, pixels)

    def __call__(self, xyz: np.ndarray) -> np.ndarray:
        known = self._projected.get(id(xyz))
        if known is not None and known[0] is xyz:
            return known[1]
        seen = self.camera.frame_pixels.get(id(xyz))  # projected for the frame's regions
        canvas_px = seen[1] if seen is not None and seen[0] is xyz else None
        if canvas_px is None:
            canvas_px = self.camera.canvas_project(xyz)
        uv = canvas_px * self.affine[0, 0] + self.affine[:2, 2]  # the affine is a scale, shift
        self._projected[id(xyz)] = (xyz, uv)
        return uv

    def homography(self, z: float) -> np.ndarray:
        return self.affine @ self.camera.canvas_homography(z)


class VirtualCamera(CameraGeometry):
    """One overhead camera of the lab, rendering BGR frames of the world (see module docstring)."""

    def __init__(self, camera: Camera, lab: Lab, seed: int | None = None) -> None:
        super().__init__(camera)
        self.lab = lab
        self.dictionary = lab.vision.aruco_dictionary
        self._check_marker_ids(lab)
        entropy = np.random.SeedSequence(seed).entropy
        self._seed = [int(entropy), zlib.crc32(camera.id.encode())]
        self._homographies: dict[float, np.ndarray] = {}
        # K [R | t] as plain floats: one point projected in Python is ~10x cheaper than NumPy's
        self._pinhole = (self.K @ np.column_stack([self.R, self.t])).tolist()
        self._card_sides: dict[float, float] = {}  # marker size → robot card side
        # this frame's items' points (id → points, canvas pixels), projected once for regions
        self.frame_pixels: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._canvas_origin, self._canvas_size, self._maps = self._canvas_layout()
        shift = np.array([[1.0, 0.0, -self._canvas_origin[0]], [0.0, 1.0, -self._canvas_origin[1]]])
        self._to_canvas = np.vstack([shift, [0.0, 0.0, 1.0]]) @ np.array(self._pinhole)
        self._vignette = self._vignetting_map()
        self._pad = math.ceil(3 * camera.blur_px) + 1
        self._textures: dict[tuple[int, int], np.ndarray] = {}
        # the last frame's redrawn parts (as ``_redrawn`` returns them without a lens)
        self._drawn: dict[tuple, tuple[np.ndarray, list[Exposure]]] = {}
        self._obstacles = obstacles(lab)
        self.sensor = (
            None
            if camera.sensor is None
            else SensorStage(camera.sensor, (self.height, self.width), self._seed)
        )
        self._raw = self._static_scene()
        self._raw_light = self._light(self._raw)
        self._static_canvas = self._optics(self._raw_light, 0, 0)
        self._static = self._to_image(self._static_canvas)
        if self.sensor is not None:  # the frame is kept as the sensor's linear mosaic
            self._static = self.sensor.mosaic(self._static)
            self.sensor.prepare_static(self._static)
        self._noise = self._noise_fields()

    # --- the canvas -------------------------------------------------------------------------
    #
    # Scenes are drawn on a canvas of undistorted pixels (shifted by an origin so that it holds
    # every pixel a distorted view needs); without lens distortion the canvas is the image.

    def canvas_project(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (N, 3) → canvas pixels (``project_ideal`` less the canvas origin, by one
        3×4 matrix)."""
        uvw = xyz @ self._to_canvas[:, :3].T + self._to_canvas[:, 3]
        return uvw[:, :2] / uvw[:, 2:3]

    def _point_pixel(self, x: float, y: float, z: float) -> tuple[float, float]:
        """One floor point → its undistorted pixel (``project_ideal``, in plain floats)."""
        (a, b, c, d), (e, f, g, h), (i, j, k, m) = self._pinhole
        w = i * x + j * y + k * z + m
        return (a * x + b * y + c * z + d) / w, (e * x + f * y + g * z + h) / w

    def canvas_homography(self, z: float) -> np.ndarray:
        """Floor plane at height z → canvas pixels (kept: a lab has a few heights)."""
        known = self._homographies.get(z)
        if known is not None:
            return known
        shift = np.array(
            [
                [1.0, 0.0, -self._canvas_origin[0]],
                [0.0, 1.0, -self._canvas_origin[1]],
                [0.0, 0.0, 1.0],
            ]
        )
        self._homographies[z] = shift @ self.homography(z)
        return self._homographies[z]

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

    def render(
        self,
        world: World,
        t: float | None = None,
        compress: bool = True,
        staging: Staging | None = None,
    ) -> np.ndarray:
        """The camera's view of the world as it is now, HxWx3 uint8 BGR.

        ``t`` is the capture time (default ``world.t``); the sensor noise is a function of the
        camera seed and t, so the same world rendered at the same t gives the same image. With
        a sensor model the frame is what a receiver decodes from the camera's JPEG, unless
        ``compress`` is False (the frame as read out, before the JPEG).
        ``staging`` adds what a test staged in the lab (reference cards, covered markers).
        """
        stamp = world.t if t is None else t
        parts = self._redrawn(self._staged_groups(world, staging))
        if self.sensor is None:
            return self._plain_frame(parts, stamp)
        quality = self.sensor.model.jpeg_quality
        if compress and quality > 0:
            return decode_jpeg(self.sensor.jpeg_over_static(parts, stamp, quality))
        return self.sensor.develop_over_static(parts, stamp)

    def render_jpeg(
        self, world: World, quality: int, t: float | None = None, staging: Staging | None = None
    ) -> bytes:
        """The frame of ``render(..., compress=False)`` as the camera sends it: baseline JPEG at
        ``quality`` with the restart interval of ``jpeg_tiles.restart_interval`` (byte for byte
        ``jpeg_tiles.encode`` of that frame). With a sensor model it is spliced: only the tiles
        the redrawn boxes touch are encoded (``SensorStage.jpeg_over_static``)."""
        stamp = world.t if t is None else t
        parts = self._redrawn(self._staged_groups(world, staging))
        if self.sensor is None:
            return jpeg_tiles.encode(self._plain_frame(parts, stamp), quality)
        return self.sensor.jpeg_over_static(parts, stamp, quality)

    def render_reference(
        self,
        markers: Sequence[tuple[int, float, float, float]],
        size_m: float | None = None,
        t: float = 0.0,
    ) -> np.ndarray:
        """The bare floor with reference markers (id, x, y, z of the face), up along floor +y."""
        size = self.lab.robots[0].marker_size_m if size_m is None else size_m
        cards = [RefPlacement(int(i), x, y, z, size) for i, x, y, z in markers]
        parts = self._redrawn(reference_groups(cards, self.dictionary, self._card_texture))
        if self.sensor is None:
            return self._plain_frame(parts, t)
        return self.sensor.round_trip(self.sensor.develop_over_static(parts, t))

    def _staged_groups(self, world: World, staging: Staging | None) -> list[Exposure]:
        groups = self._world_groups(world)
        if staging is not None:
            groups = staging.restage(groups, world.robots, self.dictionary, self._card_texture)
        return groups

    def _world_groups(self, world: World) -> list[Exposure]:
        """The moving scene as this exposure sees it: each robot, then the target."""
        groups: list[Exposure] = []
        for robot, pose, (vl, vr) in zip(
            world.robots, world.poses, world.wheel_speeds, strict=True
        ):
            v, omega = 0.5 * (vl + vr), (vr - vl) / (2.0 * robot.half_axle_m)
            z = robot.marker_height_m
            taus, span = self._instants(pose[:2], z, v, omega, robot.body_radius_m)
            start, end = (_along_arc(pose, v, omega, tau)[:2] for tau in span)
            groups.append(
                Exposure(
                    [self._robot_items(robot, *_along_arc(pose, v, omega, tau)) for tau in taus],
                    self._travel(start, end, z, len(taus)),
                )
            )
        position, velocity = world.target.position, world.target.velocity
        z = self.lab.target.height_m
        taus, span = self._instants(position, z, float(np.hypot(*velocity)), 0.0, 0.0)
        start, end = (position + velocity * tau for tau in span)
        groups.append(
            Exposure(
                [self._target_items(*(position + velocity * tau)) for tau in taus],
                self._travel(start, end, z, len(taus)),
            )
        )
        return groups

    def _travel(
        self, start: Sequence[float], end: Sequence[float], z: float, parts: int
    ) -> tuple[float, float]:
        """Image travel (canvas px) of a point at height z from start to end (floor x, y), per
        each of ``parts`` equal parts of the way."""
        if start[0] == end[0] and start[1] == end[1]:
            return (0.0, 0.0)
        (u0, v0), (u1, v1) = (self._point_pixel(float(p[0]), float(p[1]), z) for p in (start, end))
        return ((u1 - u0) / parts, (v1 - v0) / parts)

    def _robot_items(self, robot: Robot, x: float, y: float, theta: float) -> list:
        top = min(BODY_HEIGHT_M, robot.marker_height_m)
        cue = circle(
            x + 0.82 * robot.body_radius_m * math.cos(theta),
            y + 0.82 * robot.body_radius_m * math.sin(theta),
            0.14 * robot.body_radius_m,
            24,
        )
        return [
            Prism(circle(x, y, robot.body_radius_m), 0.0, top, BODY_TOP, BODY_SIDE),
            Prism(cue, top, top, HEADING_CUE),
            Card(
                self._card_texture(robot.marker_id, QUIET_ZONE_CELLS),
                x,
                y,
                robot.marker_height_m,
                theta + robot.yaw_offset_rad,
                self._card_side(robot.marker_size_m),
            ),
        ]

    def _card_side(self, marker_size_m: float) -> float:
        """A robot's card side (kept: ``card_side`` looks the dictionary up)."""
        if marker_size_m not in self._card_sides:
            side = card_side(self.dictionary, marker_size_m, QUIET_ZONE_CELLS)
            self._card_sides[marker_size_m] = side
        return self._card_sides[marker_size_m]

    def _card_texture(self, marker_id: int, quiet_cells: int) -> np.ndarray:
        """The card's texture, grey (2-D: its channels are equal, and a grey warp costs a
        third); with a sensor model split into TEXEL_SPLIT² sharp texels, so the bilinear warp
        (which mixes display values) spreads no edge over a visible width."""
        key = (marker_id, quiet_cells)
        if key not in self._textures:
            texture = card_texture(self.dictionary, marker_id, quiet_cells)
            if (texture == texture[..., :1]).all():
                texture = np.ascontiguousarray(texture[..., 0])
            if self.sensor is not None:
                texture = cv2.resize(
                    texture, None, fx=TEXEL_SPLIT, fy=TEXEL_SPLIT, interpolation=cv2.INTER_NEAREST
                )
            self._textures[key] = texture
        return self._textures[key]

    def _target_items(self, x: float, y: float) -> list:
        disc = circle(x, y, self.lab.target.radius_m)
        return [Prism(disc, 0.0, self.lab.target.height_m, TARGET_TOP, TARGET_SIDE)]

    def _instants(
        self, xy: np.ndarray, z: float, speed: float, omega: float, radius_m: float
    ) -> tuple[list[float], tuple[float, float]]:
        """Times (s, relative to the world's t) at which an object is drawn for this frame, and
        the exposure's start and end.

        Without a sensor model: now (an exposure of no length). With one: the exposure ends
        when the row of the object's centre is read out; the object is drawn at the middle of
        M equal parts of it, M = clip(⌈|ω|·radius·T / TURN_STEP_PX⌉, 1, MAX_INSTANTS) (its rim's
        image travel as it turns), its translation being smeared (see the module docstring).
        """
        model = self.camera.sensor
        if model is None:
            return [0.0], (0.0, 0.0)
        readout = 0.0
        if model.rolling_shutter_s:
            row = self._point_pixel(float(xy[0]), float(xy[1]), z)[1] / self.height
            readout = model.rolling_shutter_s * min(max(float(row), 0.0), 1.0)
        exposure = model.exposure_s
        if exposure <= 0 or (speed == 0 and omega == 0):
            return [readout], (readout, readout)
        turn_px = abs(omega) * radius_m * self._px_per_m(xy, z) * exposure
        m = min(max(math.ceil(turn_px / TURN_STEP_PX), 1), MAX_INSTANTS)
        taus = [readout - exposure * (1.0 - (k + 0.5) / m) for k in range(m)]
        return taus, (readout - exposure, readout)

    def _px_per_m(self, xy: np.ndarray, z: float) -> float:
        """Image scale near a floor point at height z (px per m, along x)."""
        x, y = float(xy[0]), float(xy[1])
        (u0, v0), (u1, v1) = self._point_pixel(x, y, z), self._point_pixel(x + 0.01, y, z)
        return math.hypot(u1 - u0, v1 - v0) / 0.01

    def _redrawn(self, groups: Iterable[Exposure]) -> list[tuple[int, int, np.ndarray]]:
        """Each cluster of moving items redrawn in its region (x0, y0, image box): uint8 display
        values, or with a sensor model the linear mosaic."""
        canvas = None if self._maps is None else self._static_canvas.copy()
        fixed = self._obstacles
        redrawn, parts, drawn = [], [], {}
        for (x0, y0, x1, y1), inner, core, members, cores in self._clusters(groups):
            if not nonempty(inner) or not nonempty(core):
                continue  # the items' blur margin reaches into the image, the items do not
            key = ((x0, y0, x1, y1), core, tuple(m.key() for m in members))
            ix0, iy0, ix1, iy1 = inner
            known = self._drawn.get(key)
            if known is not None:  # the same objects as in the last frame: still ones
                part = known[0]
            else:
                near = [o for o in fixed if self._overlaps(o, (x0, y0, x1, y1))]
                region = self._draw_region(members, near, (x0, y0, x1, y1), core, cores)
                part = region[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
                if canvas is None and self.sensor is not None:  # kept mosaiced, as it is sent
                    part = self.sensor.mosaic(part, ix0, iy0)
            drawn[key] = (part, members)  # the members hold what the key names by id
            if canvas is None:
                parts.append((ix0, iy0, part))
            else:
                canvas[iy0:iy1, ix0:ix1] = part
            redrawn.append(inner)
        self._drawn = drawn
        if canvas is None:
            return parts
        # through the lens, once the canvas is complete
        boxes = filter(nonempty, map(self._image_box, redrawn))
        lens = [(box[0], box[1], self._to_image(canvas, box)) for box in boxes]
        if self.sensor is None:
            return lens
        return [(x0, y0, self.sensor.mosaic(part, x0, y0)) for x0, y0, part in lens]

    def _plain_frame(self, parts: list[tuple[int, int, np.ndarray]], t: float) -> np.ndarray:
        """The display-space renderer's frame: the static frame, the parts, the noise."""
        frame = self._static.copy()
        for x0, y0, part in parts:
            frame[y0 : y0 + part.shape[0], x0 : x0 + part.shape[1]] = part
        self._add_noise(frame, t)
        return frame

    def _light(self, bgr: np.ndarray) -> np.ndarray:
        """What the optics act on: display values, or linear light with a sensor model."""
        return bgr if self.sensor is None else self.sensor.to_linear(bgr)

    def _canvas_light(self, canvas: np.ndarray) -> np.ndarray:
        """A supersampled canvas as what gets area-averaged: display values, or 16-bit linear
        light with a sensor model (``SensorStage.to_linear16``)."""
        return canvas if self.sensor is None else self.sensor.to_linear16(canvas)

    def _draw_region(
        self,
        members: list[Exposure],
        fixed: list[Prism],
        box: tuple[int, int, int, int],
        core: tuple[int, int, int, int],
        cores: list[tuple[int, int, int, int]] | None = None,
    ) -> np.ndarray:
        """Objects and the ``fixed`` items near them drawn over the raw static scene of a
        region ``box``, supersampled over its ``core`` (the box that holds the objects: the
        rest of the region is the static scene), each moving object smeared; then the optics.

        With no fixed items and the members' own ``cores`` apart, each member is supersampled
        over its own core only (what lies between them is the static scene: the same pixels).
        The region is drawn at the most instants of any member, and the drawings averaged.
        """
        x0, y0, x1, y1 = box
        parts = [(members, core)]
        if cores is not None and not fixed and all(map(nonempty, cores)) and _apart(cores):
            parts = [([m], c) for m, c in zip(members, cores, strict=True)]
        backgrounds = [
            (
                supersampled(self._raw[c[1] : c[3], c[0] : c[2]]),
                _Projector(self, c[0], c[1], SUPERSAMPLE),
            )
            for _, c in parts
        ]
        shared = len(parts) > 1
        count = max(len(m.instants) for m in members)
        total = None
        for k in range(count):
            region = self._raw_light[y0:y1, x0:x1].copy()
            drawings = []
            for (group, part), (background, to_canvas) in zip(parts, backgrounds, strict=True):
                drawn = [m.instants[k * len(m.instants) // count] for m in group]
                items = sorted([i for d in drawn for i in d] + fixed, key=lambda i: i.height)
                canvas = background.copy() if count > 1 else background
                for item in items:
                    item.draw(canvas, to_canvas)
                linear = self._canvas_light(canvas)
                region[_within(part, box)] = self._area(linear, part)
                drawings.append((group, part, to_canvas, drawn, items, linear))
            smears = []  # each from the drawn region, before any is added
            for group, part, to_canvas, drawn, items, linear in drawings:
                for member, own in zip(group, drawn, strict=True):
                    kernel = line_kernel(member.smear)
                    if kernel is not None:
                        smears.append(
                            self._smear(
                                linear, region, items, own, kernel, to_canvas, box, part, shared
                            )
                        )
            for smear in smears:
                region += smear
            total = region if total is None else cv2.add(total, region, dtype=cv2.CV_32F)
        if count > 1:
            total = total * np.float32(1.0 / count)
        return self._optics(total, x0, y0)

    def _area(self, canvas: np.ndarray, core: tuple[int, int, int, int]) -> np.ndarray:
        """A supersampled canvas of the box ``core`` area-averaged to image pixels (float32
        linear light from the 16-bit linear canvas with a sensor model; else uint8)."""
        averaged = area_average(canvas)
        if self.sensor is None:
            return averaged
        return averaged.astype(np.float32) * np.float32(1.0 / LINEAR_LEVELS)

    def _smear(
        self,
        linear: np.ndarray,
        region: np.ndarray,
        items: list,
        own: list,
        kernel: np.ndarray,
        to_canvas: _Projector,
        box: tuple[int, int, int, int],
        core: tuple[int, int, int, int],
        shared: bool = False,
    ) -> np.ndarray:
        """What smearing one object of a drawn region adds to it: K∗P − P − (K∗α − α)·S.

        ``linear`` is the supersampled 16-bit linear canvas of the region's ``core`` and
        ``region`` the region's light, ``items`` all it shows (in drawing order), ``own`` the
        object's. Its silhouette mask (what of it is seen: later, higher items hide it) gives
        its coverage α. Its light P is region − (1 − α)·S when it is all its ``core`` shows (S
        is then what the canvas holds beside it, pixel by pixel; ``shared``: other objects are
        drawn beside the core), else the area average of the canvas times the mask.
        """
        x0, y0, x1, y1 = box
        mask = np.zeros(linear.shape[:2], np.uint8)
        mine = {id(i) for i in own}
        for item in items:
            item.cover(mask, to_canvas, 255 if id(item) in mine else 0)
        inner = _within(core, box)
        alpha = np.zeros((y1 - y0, x1 - x0), np.float32)
        alpha[inner] = self._coverage(mask, core)
        change = _less_centre(kernel)  # K − δ: K∗x − x in one filter
        spread = cv2.filter2D(alpha, -1, change, borderType=cv2.BORDER_REPLICATE)
        behind = self._raw_light[y0:y1, x0:x1]
        if len(own) == len(items):
            # three equal channels (cvtColor: ~20% cheaper than a merge); NumPy broadcasting
            # an HxWx1 over HxWx3 costs 3x
            light = region - (1.0 - cv2.cvtColor(alpha, cv2.COLOR_GRAY2BGR)) * behind
            if shared:  # the rest of the region shows other objects
                light = _only(light, inner)
        else:
            light = np.zeros_like(region)
            seen = cv2.merge([mask.astype(np.uint16)] * 3)  # one depth: mixed ones cost 10x
            light[inner] = self._area(cv2.multiply(linear, seen, scale=1.0 / 255), core)
        smeared = cv2.filter2D(light, -1, change, borderType=cv2.BORDER_REPLICATE)
        return smeared - cv2.cvtColor(spread, cv2.COLOR_GRAY2BGR) * behind

    def _coverage(self, mask: np.ndarray, core: tuple[int, int, int, int]) -> np.ndarray:
        """A supersampled silhouette mask (0…255) of the box ``core`` as each pixel's coverage
        (float32 0…1, HxW)."""
        return area_average(mask).astype(np.float32) * np.float32(1.0 / 255.0)

    def _clusters(self, groups: Iterable[Exposure]):
        """Merge groups whose padded image boxes overlap; yield (padded box, inner box, core
        box, members, each member's core).

        Boxes are (x0, y0, x1, y1), clipped to the image, and hold each object's smear; the
        inner box (the padded box less the blur margin) is what gets written, so every written
        pixel saw all it blurs over; the core holds the objects' drawings (without smear).
        """
        pad = self._pad
        width, height = self._canvas_size
        boxes: list[list] = []
        self.frame_pixels = {}
        exposures = list(groups)
        arrays = [[i.points() for s in e.instants for i in s] for e in exposures]
        flat = [points for own in arrays for points in own]
        seen = self.canvas_project(np.vstack(flat)) if flat else np.empty((0, 2))  # at once
        start = 0
        for exposure, own in zip(exposures, arrays, strict=True):
            first = start
            for points in own:
                self.frame_pixels[id(points)] = (points, seen[start : start + len(points)])
                start += len(points)
            uv = seen[first:start]
            (lx, ly), (hx, hy) = uv.min(axis=0).tolist(), uv.max(axis=0).tolist()
            rx, ry = (math.ceil(abs(d) / 2) for d in exposure.smear)  # each drawing's smear
            cx0, cy0 = math.floor(lx) - 1, math.floor(ly) - 1
            cx1, cy1 = math.ceil(hx) + 2, math.ceil(hy) + 2
            x0, y0, x1, y1 = cx0 - pad - rx, cy0 - pad - ry, cx1 + pad + rx, cy1 + pad + ry
            if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
                continue
            boxes.append([x0, y0, x1, y1, [exposure], [(cx0, cy0, cx1, cy1)]])
        merged = True
        while merged:  # plain ints: a few dozen comparisons a frame
            merged = False
            for a, b in itertools.combinations(range(len(boxes)), 2):
                p, q = boxes[a], boxes[b]
                if p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]:
                    boxes[a] = [
                        min(p[0], q[0]),
                        min(p[1], q[1]),
                        max(p[2], q[2]),
                        max(p[3], q[3]),
                        p[4] + q[4],
                        p[5] + q[5],
                    ]
                    del boxes[b]
                    merged = True
                    break
        for x0, y0, x1, y1, members, cores in boxes:
            box = self._clip(x0, y0, x1, y1)
            lo_x, lo_y, hi_x, hi_y = zip(*cores, strict=True)
            core = (min(lo_x), min(lo_y), max(hi_x), max(hi_y))
            inner = self._clip(x0 + pad, y0 + pad, x1 - pad, y1 - pad)
            yield box, inner, _within_box(core, box), members, [_within_box(c, box) for c in cores]

    def _clip(self, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        width, height = self._canvas_size
        return (max(x0, 0), max(y0, 0), min(x1, width), min(y1, height))

    def _overlaps(self, item: Prism, box: tuple[int, int, int, int]) -> bool:
        uv = self.canvas_project(item.points())
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        return bool(lo[0] < box[2] and hi[0] > box[0] and lo[1] < box[3] and hi[1] > box[1])

    # --- the static scene and the optics ----------------------------------------------------

    def _static_scene(self) -> np.ndarray:
        """Floor, walls and obstacles without optics (drawn once)."""
        texture, to_floor = floor_texture(self.lab.arena.width_m, self.lab.arena.height_m)
        image = cv2.warpPerspective(
            texture,
            self.canvas_homography(0.0) @ to_floor,
            self._canvas_size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=LAB_FLOOR,
        )
        identity = _Projector(self, 0, 0, 1)
        for item in sorted(walls(self.lab) + obstacles(self.lab), key=lambda i: i.height):
            item.draw(image, identity)
        return image

    def _vignetting_map(self) -> np.ndarray:
        """Canvas gain 1 − v ρ², ρ: distance from the principal point over the half-diagonal;
        three equal channels (NumPy broadcasting an HxWx1 over HxWx3 costs 3x)."""
        width, height = self._canvas_size
        cx, cy = self.K[:2, 2] - self._canvas_origin
        u = (np.arange(width) - cx) / (self.width / 2)
        v = (np.arange(height) - cy) / (self.height / 2)
        rho2 = (u[None, :] ** 2 + v[:, None] ** 2) / 2
        return cv2.merge([(1.0 - self.camera.vignetting * rho2).astype(np.float32)] * 3)

    def _optics(self, region: np.ndarray, x0: int, y0: int) -> np.ndarray:
        """Vignetting then lens blur of an image region whose top-left pixel is (x0, y0).

        On uint8 display values, or on float32 linear light with a sensor model.
        """
        h, w = region.shape[:2]
        gain = self._vignette[y0 : y0 + h, x0 : x0 + w]
        if self.sensor is not None:
            out = region * gain
        else:
            out = np.clip(region * gain + 0.5, 0, 255).astype(np.uint8)
        sigma = self.camera.blur_px
        if sigma > 0:
            k = 2 * math.ceil(3 * sigma) + 1
            out = cv2.GaussianBlur(out, (k, k), sigma)
        return out

    def _noise_fields(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Positive and negative parts of a Gaussian noise field a little larger than the frame."""
        if self.camera.noise_std <= 0 or self.sensor is not None:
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


def _within(
    inner: tuple[int, int, int, int], box: tuple[int, int, int, int]
) -> tuple[slice, slice]:
    """The slices of ``box``'s array that hold the box ``inner`` (inside it)."""
    return np.s_[inner[1] - box[1] : inner[3] - box[1], inner[0] - box[0] : inner[2] - box[0]]


def _apart(boxes: list[tuple[int, int, int, int]]) -> bool:
    """No two of the boxes overlap."""
    return not any(
        p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]
        for p, q in itertools.combinations(boxes, 2)
    )


def _less_centre(kernel: np.ndarray) -> np.ndarray:
    """``kernel`` less the identity: filtering by it gives K∗x − x."""
    out = kernel.copy()
    out[out.shape[0] // 2, out.shape[1] // 2] -= 1.0
    return out


def _only(image: np.ndarray, inner: tuple[slice, slice]) -> np.ndarray:
    """``image`` zero outside the slices ``inner``."""
    out = np.zeros_like(image)
    out[inner] = image[inner]
    return out


def _within_box(
    inner: tuple[int, int, int, int], box: tuple[int, int, int, int]
) -> tuple[int, int, int, int]:
    """``inner`` clipped to ``box``."""
    return (
        max(inner[0], box[0]),
        max(inner[1], box[1]),
        min(inner[2], box[2]),
        min(inner[3], box[3]),
    )


def supersampled(image: np.ndarray) -> np.ndarray:
    """Each pixel repeated into a SUPERSAMPLE² block: OpenCV's nearest resize along x, rows
    repeated by NumPy (2.5× cheaper than a nearest resize of both)."""
    h, w = image.shape[:2]
    wide = cv2.resize(image, (w * SUPERSAMPLE, h), interpolation=cv2.INTER_NEAREST)
    return np.repeat(wide, SUPERSAMPLE, axis=0)


def area_average(canvas: np.ndarray) -> np.ndarray:
    """A supersampled canvas averaged over each SUPERSAMPLE² block: halved by bilinear
    resizes (at exactly ½ a bilinear sample is the 2×2 mean), 2–4× cheaper than INTER_AREA."""
    out = canvas
    for _ in range(int(math.log2(SUPERSAMPLE))):
        out = cv2.resize(
            out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_LINEAR
        )
    return out


def decode_jpeg(data: bytes) -> np.ndarray:
    """A JPEG's BGR image, as a receiver decodes it."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _along_arc(pose: np.ndarray, v: float, omega: float, tau: float) -> tuple[float, float, float]:
    """A unicycle's pose τ s from ``pose`` at speed v and turn rate ω (midpoint rule: exact for
    straight lines, within ω²τ² of the arc)."""
    x, y, theta = pose
    mid = theta + 0.5 * omega * tau
    return x + v * tau * math.cos(mid), y + v * tau * math.sin(mid), theta + omega * tau


def line_kernel(travel: tuple[float, float]) -> np.ndarray | None:
    """The smear of an image moving by ``travel`` (px, x and y) during an exposure: the average
    of its copies shifted (to the nearest pixel) at SMEAR_SAMPLES_PER_PX steps per px along the
    travel, centred on no shift; None below one step.

    Point-symmetric (``np.rint`` is odd), so a smeared edge stays centred where it was at
    mid-exposure; for a travel of L px its spread is the box's, σ = L/√12, to within the
    rounding to pixels (½ px; 2.3 px: 0.76 px, not 0.66).
    """
    length = math.hypot(*travel)
    if length * SMEAR_SAMPLES_PER_PX < 1:
        return None
    n = math.ceil(length * SMEAR_SAMPLES_PER_PX) + 1
    steps = ((np.arange(n) + 0.5) / n - 0.5)[:, None] * np.asarray(travel)[None, :]
    shifts = np.rint(steps).astype(int)
    r = int(np.abs(shifts).max())
    side = 2 * r + 1
    hits = np.bincount((shifts[:, 1] + r) * side + shifts[:, 0] + r, minlength=side * side)
    return (hits.astype(np.float32) * np.float32(1.0 / n)).reshape(side, side)
