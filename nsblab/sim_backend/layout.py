"""Where reference markers go for calibrating a virtual camera (``nsblab render --reference``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from nsblab.camera_model import (
    REFERENCE_FIRST_ID,
    REFERENCE_QUIET_ZONE_CELLS,
    CameraGeometry,
    card_side,
)
from nsblab.config.schema import Camera, Lab
from nsblab.errors import UserError

REFERENCE_IDS = tuple(range(REFERENCE_FIRST_ID, REFERENCE_FIRST_ID + 20))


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
    side = card_side(lab.vision.aruco_dictionary, size, REFERENCE_QUIET_ZONE_CELLS)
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
