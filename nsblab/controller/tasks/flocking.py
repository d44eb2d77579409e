"""Flocking: cohesion towards the members' mean and alignment of their measured headings.

Members S (``robots:``, every robot when absent), p̄ their mean and ĥ the unit mean of their
measured headings, ĥ = Σ_j (cos θ_j, sin θ_j)/‖·‖ (``Formation.headings``; the direction of ċ
when the sum vanishes, else 0). p̄ and ĥ are held fixed over the step, as the target is:

    σ_i = p_i (m),   J = I₂ on each member's columns,
    σ_{d,i} − σ_i = e_i = (p̄ − p_i) · max(0, 1 − R_c/‖p̄ − p_i‖) (m)   (cohesion beyond R_c),
    σ̇_{d,i} = v_f ĥ (m/s)                                            (alignment),

so v_i = (v_f ĥ + Λ e_i)/(1 + λ²): the flock drifts along its mean heading at ``speed_m_s`` and
pulls in only the members farther than ``cohesion_radius_m`` from p̄. Separation comes from
obstacle avoidance above it (the other robots are its obstacles). Telemetry: per robot ‖e_i‖.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import FlockingParams
from nsblab.controller.tasks.base import Formation, MemberPositionsTask

VANISHING = 1e-9  # a heading sum shorter than this (per member) has no direction


class FlockingTask(MemberPositionsTask):
    type_name = "flocking"
    Params = FlockingParams
    title = "flocking"

    def _cohesion(self, p: np.ndarray) -> np.ndarray:
        to_mean = p.mean(axis=0) - p
        dist = np.hypot(to_mean[:, 0], to_mean[:, 1])
        pull = np.maximum(0.0, 1.0 - self.params.cohesion_radius_m / np.maximum(dist, 1e-12))
        return to_mean * pull[:, None]

    def heading(self, f: Formation) -> np.ndarray:
        """ĥ (2,): the members' mean measured heading as a unit vector."""
        rows = self.members(f)
        if f.headings is not None and len(rows):
            theta = f.headings[rows]
            total = np.array([np.cos(theta).sum(), np.sin(theta).sum()])
            norm = float(np.hypot(*total))
            if norm > VANISHING * len(rows):
                return total / norm
        speed = float(np.hypot(*f.target_velocity))
        return f.target_velocity / speed if speed > 0 else np.zeros(2)

    def desired(self, f: Formation) -> np.ndarray:
        p = f.points[self.members(f)]
        return (p + self._cohesion(p)).reshape(-1)

    def error(self, f: Formation) -> np.ndarray:
        return self._cohesion(f.points[self.members(f)]).reshape(-1)

    def desired_rate(self, f: Formation) -> np.ndarray:
        return np.tile(self.params.speed_m_s * self.heading(f), len(self.members(f)))
