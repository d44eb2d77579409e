"""Rigid formation: the members hold given positions relative to each other (any shape).

Members S = {a_1 … a_μ} (``robots:``, every robot when absent) with offsets s_j (m), given as
``offsets`` in ``robots`` order or by ``shape`` with ``spacing_m`` (``line`` along x, ``wedge``
a V opening backwards from the first member, ``circle`` with neighbours ``spacing_m`` apart). The
offsets are rotated by R(φ): φ = ``rotation_rad``, or with ``frame: motion`` the heading of the
target velocity ċ (held while ‖ċ‖ < 1 mm/s). The anchor a_0 is the ``leader`` if given and
present, else the first member present; the other members are the rows j = 1 … n.

Without a leader, for j = 1 … n (n = μ − 1):

    σ_j = p_{a_j} − p_{a_0} (m),   σ_{d,j} = R(φ)(s_j − s_0),   row block j of J: +I₂ at a_j and
    −I₂ at a_0, so J Jᵀ + λ² I = ((1 + λ²) I_n + 1 1ᵀ) ⊗ I₂ with the closed-form inverse
    (I_n − 1 1ᵀ/(μ + λ²))/(1 + λ²) ⊗ I₂: O(μ). The minimum-norm velocity has zero mean, so the
    anchor is not privileged: the formation's position is left to lower-priority tasks.

With a leader L the leader is held fixed over the step (as the target is) and its columns are
dropped: row block j has +I₂ at a_j only and J Jᵀ + λ² I = (1 + λ²) I. The leader moves through
a lower task (e.g. ``go_to_point`` with ``robots: [L]``), which this task's null space leaves free.
"""

from __future__ import annotations

import math

import numpy as np

from nsblab.config.tasks import FormationParams
from nsblab.controller.tasks.base import Formation, Task, TaskStep, robot_columns

STILL_M_S = 1e-3  # below this target speed ``frame: motion`` keeps its last heading


def shape_offsets(shape: str, count: int, spacing: float) -> np.ndarray:
    """Offsets (count, 2) in m of a named shape, first member first."""
    j = np.arange(count, dtype=float)
    if shape == "line":
        return np.column_stack(((j - (count - 1) / 2) * spacing, np.zeros(count)))
    if shape == "wedge":
        rank = np.ceil(j / 2)  # 0, 1, 1, 2, 2, …: pairs of members behind the apex
        side = np.where(j % 2 == 1, 1.0, -1.0)
        angle = math.pi / 4
        return np.column_stack(
            (-rank * spacing * math.cos(angle), side * rank * spacing * math.sin(angle))
        )
    radius = spacing / (2 * math.sin(math.pi / count)) if count > 1 else 0.0
    turn = 2 * math.pi * j / count
    return np.column_stack((radius * np.cos(turn), radius * np.sin(turn)))


class FormationTask(Task):
    type_name = "formation"
    Params = FormationParams
    error_unit = "m"
    title = "rigid formation"

    def setup(self) -> None:
        p = self.params
        self._ids = list(p.robots) if p.robots is not None else list(self.context.robot_ids)
        if p.offsets is not None:
            self._offsets = np.array([[o.x, o.y] for o in p.offsets], dtype=float)
        else:
            self._offsets = shape_offsets(p.shape, len(self._ids), p.spacing_m)
        self._heading = float(p.rotation_rad)

    def members(self, f: Formation) -> np.ndarray:
        return f.rows_of(self._ids)

    def _layout(self, f: Formation) -> tuple[np.ndarray, np.ndarray, int | None, bool]:
        """Rows of the followers (n,), their desired offsets from the anchor R(φ)(s_j − s_0)
        (n, 2), the anchor's row (None: no member present) and whether it is a fixed leader."""
        seen = set(range(f.size) if f.ids is None else f.ids.tolist())
        present = [k for k, i in enumerate(self._ids) if i in seen]
        if not present:
            return np.zeros(0, dtype=int), np.zeros((0, 2)), None, False
        rows = f.rows_of([self._ids[k] for k in present])
        leader = self.params.leader
        present_ids = [self._ids[k] for k in present]
        first = present_ids.index(leader) if leader in present_ids else 0
        offsets = self._offsets[present] @ self._rotation(f).T
        keep = np.arange(len(rows)) != first
        is_leader = leader is not None and present_ids[first] == leader
        return rows[keep], offsets[keep] - offsets[first], int(rows[first]), is_leader

    def _rotation(self, f: Formation) -> np.ndarray:
        if self.params.frame == "motion":
            vx, vy = f.target_velocity
            if math.hypot(vx, vy) >= STILL_M_S:
                self._heading = math.atan2(vy, vx)
        c, s = math.cos(self._heading), math.sin(self._heading)
        return np.array([[c, -s], [s, c]])

    def value(self, f: Formation) -> np.ndarray:
        followers, _, anchor, _ = self._layout(f)
        if anchor is None:
            return np.zeros(0)
        return (f.points[followers] - f.points[anchor]).reshape(-1)

    def desired(self, f: Formation) -> np.ndarray:
        return self._layout(f)[1].reshape(-1)

    def jacobian(self, f: Formation) -> np.ndarray:
        followers, _, anchor, leader = self._layout(f)
        jac = np.zeros((2 * len(followers), 2 * f.size))
        rows = np.arange(2 * len(followers))
        jac[rows, robot_columns(followers).ravel()] = 1.0
        if anchor is not None and not leader:
            jac[rows, np.tile([2 * anchor, 2 * anchor + 1], len(followers))] = -1.0
        return jac

    def linearize(self, f: Formation) -> FormationStep:
        followers, offsets, anchor, leader = self._layout(f)
        error = np.zeros(0)
        if anchor is not None:
            error = (offsets - (f.points[followers] - f.points[anchor])).reshape(-1)
        return FormationStep(f.size, error, followers, anchor, leader, self.gain, self.damping)


class FormationStep(TaskStep):
    """Rows (2n,): σ̃_j per follower; J v = v_{a_j} − v_{a_0} (the leader's term dropped)."""

    def __init__(
        self,
        size: int,
        error: np.ndarray,
        followers: np.ndarray,
        anchor: int | None,
        leader: bool,
        gain: float,
        damping: float,
    ) -> None:
        super().__init__(size, error, gain, damping)
        self.followers = followers
        self.anchor = anchor
        self.leader = leader  # the anchor is a leader, held fixed: its columns are dropped

    def apply(self, v: np.ndarray) -> np.ndarray:
        out = v[self.followers]
        if not self.leader and self.anchor is not None:
            out = out - v[self.anchor]
        return out.reshape(-1)

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        blocks = y.reshape(-1, 2)
        out = np.zeros((self.size, 2))
        out[self.followers] = blocks
        if not self.leader and self.anchor is not None:
            out[self.anchor] -= blocks.sum(axis=0)
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        blocks = y.reshape(-1, 2)
        a = 1.0 + self.damping**2
        if self.leader:
            return (blocks / a).reshape(-1)
        mu = len(self.followers) + 1
        return ((blocks - blocks.sum(axis=0) / (mu + self.damping**2)) / a).reshape(-1)

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.arange(self.rows)
        cols = robot_columns(self.followers).ravel()
        ones = np.ones(self.rows)
        if self.leader or self.anchor is None:
            return rows, cols, ones
        anchor_cols = np.tile(robot_columns(np.array([self.anchor])).ravel(), len(self.followers))
        return np.r_[rows, rows], np.r_[cols, anchor_cols], np.r_[ones, -ones]

    def robot_error(self) -> np.ndarray:
        """Per robot ‖σ̃_j‖ (m) of its position relative to the anchor, 0 for the others."""
        out = np.zeros(self.size)
        out[self.followers] = np.hypot(*self.error.reshape(-1, 2).T)
        return out
