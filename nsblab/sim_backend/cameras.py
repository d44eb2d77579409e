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
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from nsblab.camera_model import QUIET_ZONE_CELLS, CameraGeometry, aruco_dictionary, card_side
from nsblab.config.schema import Camera, Lab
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
from nsblab.sim_backend.world import World

SUPERSAMPLE = 4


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

    def render(
        self, world: World, t: float | None = None, staging: Staging | None = None
    ) -> np.ndarray:
        """The camera's view of the world as it is now, HxWx3 uint8 BGR.

        ``t`` is the capture time (default ``world.t``); the sensor noise is a function of the
        camera seed and t, so the same world rendered at the same t gives the same image.
        ``staging`` adds what a test staged in the lab (reference cards, covered markers).
        """
        groups = self._world_groups(world)
        if staging is not None:
            groups = staging.restage(groups, world.robots, self.dictionary)
        return self._compose(groups, world.t if t is None else t)

    def render_reference(
        self,
        markers: Sequence[tuple[int, float, float, float]],
        size_m: float | None = None,
        t: float = 0.0,
    ) -> np.ndarray:
        """The bare floor with reference markers (id, x, y, z of the face), up along floor +y."""
        size = self.lab.robots[0].marker_size_m if size_m is None else size_m
        cards = [RefPlacement(int(i), x, y, z, size) for i, x, y, z in markers]
        return self._compose(reference_groups(cards, self.dictionary), t)

    def _world_groups(self, world: World) -> list[list]:
        """Drawable items of the moving scene, grouped per object: each robot, the target."""
        groups: list[list] = []
        for robot, (x, y, theta) in zip(world.robots, world.poses, strict=True):
            top = min(BODY_HEIGHT_M, robot.marker_height_m)
            cue = circle(
                x + 0.82 * robot.body_radius_m * math.cos(theta),
                y + 0.82 * robot.body_radius_m * math.sin(theta),
                0.14 * robot.body_radius_m,
                24,
            )
            groups.append(
                [
                    Prism(circle(x, y, robot.body_radius_m), 0.0, top, BODY_TOP, BODY_SIDE),
                    Prism(cue, top, top, HEADING_CUE),
                    Card(
                        card_texture(self.dictionary, robot.marker_id, QUIET_ZONE_CELLS),
                        x,
                        y,
                        robot.marker_height_m,
                        theta + robot.yaw_offset_rad,
                        card_side(self.dictionary, robot.marker_size_m, QUIET_ZONE_CELLS),
                    ),
                ]
            )
        tx, ty = world.target.position
        groups.append(
            [
                Prism(
                    circle(tx, ty, world.target.radius_m),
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
        fixed = obstacles(self.lab)
        redrawn = []
        for (x0, y0, x1, y1), inner, items in self._clusters(groups):
            if not nonempty(inner):
                continue  # the items' blur margin reaches into the image, the items do not
            items += [o for o in fixed if self._overlaps(o, (x0, y0, x1, y1))]
            region = self._draw_region(items, x0, y0, x1, y1)
            ix0, iy0, ix1, iy1 = inner
            canvas[iy0:iy1, ix0:ix1] = region[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
            redrawn.append(inner)
        if self._maps is not None:  # through the lens, once the canvas is complete
            for bx0, by0, bx1, by1 in filter(nonempty, map(self._image_box, redrawn)):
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
