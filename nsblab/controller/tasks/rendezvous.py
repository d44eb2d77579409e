"""Rendezvous: the members meet at their mean, optionally at a given point or the target.

Members S = {a_1 … a_μ} (``robots:``, every robot when absent), p̄ = (1/μ) Σ_j p_{a_j}, and
P = I_μ − 1 1ᵀ/μ (⊗ I₂ implied):

    σ = (p_{a_j} − p̄)_j ∈ R^{2μ} (m),   σ_d = 0,   J = P on the members' columns.

P is symmetric and idempotent (rank 2μ − 2), so J Jᵀ + λ² I = P + λ² I and the damped inverse is
closed form and exact despite the rank: J^# y = P y/(1 + λ²), N v = v − P v/(1 + λ²) on S.
``at: {x, y}`` or ``at: target`` adds the rows σ = p̄ (m), σ_d = g (σ̇_d = ċ for the target),
J = (1/μ)[I₂ … I₂]; they are orthogonal to P's rows, so the Gram is block-diagonal with the
centroid block (1/μ + λ²) I₂. Telemetry: per robot ‖p_i − p̄‖ (m).
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import RendezvousParams
from nsblab.controller.tasks.base import Formation, Task, TaskStep, robot_columns


class RendezvousTask(Task):
    type_name = "rendezvous"
    Params = RendezvousParams
    error_unit = "m"
    title = "rendezvous"

    def setup(self) -> None:
        at = self.params.at
        self._goal = None if at is None or at == "target" else np.array([at.x, at.y])

    def _meeting(self, f: Formation) -> tuple[np.ndarray, np.ndarray | None]:
        """The meeting point g (2,) or None, and its velocity (2,) or None."""
        if self.params.at == "target":
            return f.target, f.target_velocity
        return self._goal, None

    def value(self, f: Formation) -> np.ndarray:
        p = f.points[self.members(f)]
        mean = p.mean(axis=0)
        sigma = (p - mean).reshape(-1)
        return sigma if self.params.at is None else np.r_[sigma, mean]

    def desired(self, f: Formation) -> np.ndarray:
        count = len(self.members(f))
        goal, _ = self._meeting(f)
        return np.zeros(2 * count) if goal is None else np.r_[np.zeros(2 * count), goal]

    def desired_rate(self, f: Formation) -> np.ndarray | None:
        _, rate = self._meeting(f)
        return None if rate is None else np.r_[np.zeros(2 * len(self.members(f))), rate]

    def jacobian(self, f: Formation) -> np.ndarray:
        return self.linearize(f).jacobian()

    def linearize(self, f: Formation) -> RendezvousStep:
        rows = self.members(f)
        p = f.points[rows]
        mean = p.mean(axis=0) if len(rows) else np.zeros(2)
        error = (mean - p).reshape(-1)
        goal, rate = self._meeting(f)
        centre = None if goal is None else goal - mean
        sigma_dot_d = None
        if rate is not None:
            sigma_dot_d = np.r_[np.zeros(2 * len(rows)), rate]
        step = RendezvousStep(f.size, rows, error, centre, self.gain, self.damping, sigma_dot_d)
        return step


class RendezvousStep(TaskStep):
    """Rows: (p̄ − p_j)_j (2μ), then g − p̄ (2) when there is a meeting point."""

    def __init__(
        self,
        size: int,
        members: np.ndarray,
        relative: np.ndarray,
        centre: np.ndarray | None,
        gain: float,
        damping: float,
        sigma_dot_d: np.ndarray | None = None,
    ) -> None:
        error = relative if centre is None else np.r_[relative, centre]
        super().__init__(size, error, gain, damping, sigma_dot_d)
        self.members = members
        self.mu = len(members)
        self.centred = centre is not None

    def _split(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        blocks = y[: 2 * self.mu].reshape(-1, 2)
        return blocks, (y[2 * self.mu :] if self.centred else None)

    def apply(self, v: np.ndarray) -> np.ndarray:
        w = v[self.members]
        mean = w.mean(axis=0) if self.mu else np.zeros(2)
        relative = (w - mean).reshape(-1)
        return np.r_[relative, mean] if self.centred else relative

    def apply_transpose(self, y: np.ndarray) -> np.ndarray:
        blocks, centre = self._split(y)
        out = np.zeros((self.size, 2))
        if self.mu:
            out[self.members] = blocks - blocks.mean(axis=0)
            if centre is not None:
                out[self.members] += centre / self.mu
        return out

    def solve_gram(self, y: np.ndarray) -> np.ndarray:
        # (P + λ²I)⁻¹: 1/(1 + λ²) on the range of P, 1/λ² on the mean; the centroid block
        # is (1/μ + λ²) I₂. apply_pinv avoids the 1/λ² by the closed form below.
        blocks, centre = self._split(y)
        mean = blocks.mean(axis=0)
        lam2 = self.damping**2
        relative = ((blocks - mean) / (1 + lam2) + mean / lam2).reshape(-1)
        if centre is None:
            return relative
        return np.r_[relative, centre / (1.0 / self.mu + lam2)]

    def apply_pinv(self, y: np.ndarray) -> np.ndarray:
        """J^# y = P y_rel/(1 + λ²) + (1/μ) y_c/(1/μ + λ²) on every member."""
        blocks, centre = self._split(y)
        out = np.zeros((self.size, 2))
        if not self.mu:
            return out
        out[self.members] = (blocks - blocks.mean(axis=0)) / (1 + self.damping**2)
        if centre is not None:
            out[self.members] += (centre / self.mu) / (1.0 / self.mu + self.damping**2)
        return out

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mu = self.mu
        p = np.eye(mu) - 1.0 / mu if mu else np.zeros((0, 0))
        j, k = np.nonzero(np.abs(p) > 0)
        cols = robot_columns(self.members)
        rows = np.r_[2 * j, 2 * j + 1]
        columns = np.r_[cols[k, 0], cols[k, 1]]
        values = np.r_[p[j, k], p[j, k]]
        if self.centred:
            rows = np.r_[rows, np.full(mu, 2 * mu), np.full(mu, 2 * mu + 1)]
            columns = np.r_[columns, cols[:, 0], cols[:, 1]]
            values = np.r_[values, np.full(2 * mu, 1.0 / mu)]
        return rows, columns, values

    def robot_error(self) -> np.ndarray:
        """Per robot ‖p_i − p̄‖ (m), 0 for the robots that are not members."""
        out = np.zeros(self.size)
        blocks, _ = self._split(self.error)
        out[self.members] = np.hypot(blocks[:, 0], blocks[:, 1])
        return out
