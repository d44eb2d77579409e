"""Static regions and the arena boundary as a task: keep every point P inside or outside a region.

The region is a circle (centre c, radius R) or a polygon (vertices v_0 … v_{n−1}, any order);
``shape: arena`` is the arena's rectangle [0, w] × [0, h]. s(p) is the signed distance (m) from p
to the region's boundary, positive on the side the robots must keep to (``keep``):

    circle:  s = ±(R − ‖p − c‖)   (+ for inside),
    polygon: s = ±min_e dist(p, e) over the edges e, + when p is on the kept side (inside by the
             even–odd rule),

and ∇s(p) is the unit vector from the nearest boundary point q(p) to p, times the side (for the
circle ∓(p − c)/‖p − c‖). Per member i an inequality, as obstacle avoidance:

    σ_i = s(p_i) (m),   σ_i ≥ σ_d = ``margin_m``,   active while σ_i < σ_d,   row i of J: ∇s(p_i)ᵀ.

Rows of different robots share no column, so J Jᵀ is diagonal and the structured step is the
obstacle task's ``ObstacleStep`` (set-based release included); ``value``/``jacobian`` are the
dense specification it is tested against. s is not differentiable where two edges are equally
near (inside a polygon, along its medial axis). Highest priority by default
(``priority: highest``); several regions are several entries with their own ``name``.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import BoundaryParams
from nsblab.controller.tasks.base import Formation, Task, robot_columns
from nsblab.controller.tasks.obstacle_avoidance import ObstacleStep


def polygon_distance(
    p: np.ndarray, vertices: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point (l, 2): distance to the polygon's boundary (l,), the nearest boundary point
    (l, 2) and whether it is inside (l,) by the even–odd rule."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    ab = b - a  # (n, 2)
    ap = p[:, None, :] - a[None, :, :]  # (l, n, 2)
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(p[:, None, :] - q, axis=-1)
    k = d.argmin(axis=1)
    rows = np.arange(len(p))
    y = p[:, 1:2]
    straddles = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    slope = ab[:, 0] / np.where(ab[:, 1] == 0, np.inf, ab[:, 1])
    crossing_x = a[None, :, 0] + (y - a[None, :, 1]) * slope[None]
    inside = (straddles & (p[:, 0:1] < crossing_x)).sum(axis=1) % 2 == 1
    return d[rows, k], q[rows, k], inside


class BoundaryTask(Task):
    type_name = "boundary"
    Params = BoundaryParams
    inequality = True
    error_unit = "m"
    title = "keep to a region"

    def setup(self) -> None:
        p = self.params
        self.sign = 1.0 if p.keep == "inside" else -1.0
        self.threshold = self.context.singular_threshold
        if p.shape == "circle":
            self.centre = np.array([p.centre.x, p.centre.y])
            self.radius = float(p.radius_m)
            return
        if p.shape == "arena":
            w, h = self.context.arena
            self.vertices = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float)
        else:
            self.vertices = np.array([[v.x, v.y] for v in p.vertices], dtype=float)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """s(p) (l,) in m and ∇s (l, 2), for points (l, 2)."""
        if self.params.shape == "circle":
            diff = points - self.centre
            dist = np.hypot(diff[:, 0], diff[:, 1])
            away = diff / np.maximum(dist, self.threshold)[:, None]
            return self.sign * (self.radius - dist), -self.sign * away
        dist, nearest, inside = polygon_distance(points, self.vertices)
        side = np.where(inside, 1.0, -1.0) * self.sign  # + on the kept side
        away = (points - nearest) / np.maximum(dist, self.threshold)[:, None]
        return side * dist, side[:, None] * away

    def value(self, f: Formation) -> np.ndarray:
        return self.signed_distance(f.points[self.members(f)])[0]

    def desired(self, f: Formation) -> float:
        return self.params.margin_m

    def jacobian(self, f: Formation) -> np.ndarray:
        rows = self.members(f)
        grad = self.signed_distance(f.points[rows])[1]
        jac = np.zeros((len(rows), 2 * f.size))
        np.put_along_axis(jac, robot_columns(rows), grad, axis=1)
        return jac

    def robot_errors(self, f: Formation, error: np.ndarray) -> np.ndarray:
        out = np.zeros(f.size)
        out[self.members(f)] = error
        return out

    def linearize(self, f: Formation) -> ObstacleStep:
        rows = self.members(f)
        s, grad = self.signed_distance(f.points[rows])
        active = np.flatnonzero(s < self.params.margin_m)
        return ObstacleStep(
            f.size,
            rows[active],
            grad[active],
            self.params.margin_m - s[active],
            self.gain,
            self.damping,
            self.params.activation == "set_based",
        )
