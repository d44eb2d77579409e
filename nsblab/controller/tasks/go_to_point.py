"""Go to a point, for one robot or a subset of the team: a local task (paper eq. 7–8).

For the members S = {a_1 … a_μ} (``robots:``, every robot when absent) and their goals g_j (one
goal for all, one per member in ``robots`` order, or the target c):

    σ = (p_{a_1}; …; p_{a_μ}) ∈ R^{2μ} (m),   σ_d = (g_1; …; g_μ) (m),
    σ̇_d = (ċ; …; ċ) (m/s) when the goal is the target, else 0,
    J = [0 … I₂ … 0] per member: ones on the member's own columns (2a_j, 2a_j + 1).

The command of eq. (8), q*_k = J_k^# (σ̇_d + Λ σ̃) of the members' own Jacobian J_k = I_{2μ},
embedded with zeros for the other robots, is exactly the damped pseudo-inverse of the embedded
J above: its rows touch only the members' columns, so the other robots get 0 (eq. 9).

Written on the dense default path only (value and Jacobian: ``MemberPositionsTask``), as a user
task would be.
"""

from __future__ import annotations

import numpy as np

from nsblab.config.tasks import GoToPointParams
from nsblab.controller.tasks.base import Formation, MemberPositionsTask


class GoToPointTask(MemberPositionsTask):
    type_name = "go_to_point"
    Params = GoToPointParams
    title = "go to point"

    def setup(self) -> None:
        goal = self.params.goal
        if goal == "target":
            self._goals = None
        else:
            points = goal if isinstance(goal, list) else [goal]
            self._goals = np.array([[g.x, g.y] for g in points], dtype=float)

    def desired(self, f: Formation) -> np.ndarray:
        count = len(self.members(f))
        if self._goals is None:
            return np.tile(f.target, count)
        if len(self._goals) == 1:
            return np.tile(self._goals[0], count)
        ids = np.arange(f.size) if f.ids is None else f.ids
        present = np.isin(self.params.robots, ids)  # the goals of the members present
        return self._goals[present].reshape(-1)

    def desired_rate(self, f: Formation) -> np.ndarray | None:
        if self._goals is not None:
            return None
        return np.tile(f.target_velocity, len(self.members(f)))
