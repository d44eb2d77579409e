"""NSB composition of the task velocities, eq. (3)–(4), nested or with augmented projectors.

``nested`` (the paper, eq. (4)):

    v̄_1 = v_1,   v̄_k = N_1 N_2 … N_{k−1} v_k,   N_i = I − J_i^# J_i,

applied right to left as operators on vectors (``TaskStep.project``), never as 2l×2l matrices:
O(k² l) for k tasks. ``augmented``:

    v̄_k = N_{1…k−1} v_k,   N_{1…k−1} = I − J_A^# J_A,   J_A = [J_1; …; J_{k−1}],

the projector of the stacked Jacobian, which keeps the hierarchy exact when the individual
projectors do not commute. Its Gram matrix J_A J_Aᵀ + λ² I couples the tasks; it is solved
densely for small teams and otherwise with a sparse LU (every task's Jacobian has O(l)
non-zeros; with the COLAMD ordering the factors keep O(l) non-zeros, the centroid's two full
rows being eliminated last — ~20 ms for 5000 robots). The result is (n_tasks, l, 2): every task's
velocity per robot, projected, before any saturation scaling.

``compose`` settles the conditional rows of inequality tasks first (see
``tasks.obstacle_avoidance``): it composes once without them, lets each such task keep the rows
that the lower-priority velocity Σ_{j>k} v̄_j makes necessary, and composes again — and again
while a row still released is not opened by the new composition (keeping a row changes what the
lower tasks ask of the *other* robots: a rendezvous blocked at one robot pulls the others
harder). Rows are only added, so it settles within a few passes (``SETTLE_PASSES``, then every
candidate row is kept). When no row is conditional (no robot inside its safety distance) there
is a single pass.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from nsblab.controller.tasks.base import TaskStep

if TYPE_CHECKING:  # scipy.sparse is imported by the large teams that use it (~0.2 s at start)
    from scipy import sparse

DENSE_AUGMENTED_MAX = 240  # up to this many columns (2l) the augmented Gram is solved densely
SETTLE_PASSES = 8  # compositions that may add released rows before all candidates are kept


Combine = Callable[[Sequence[TaskStep]], np.ndarray]


def compose(steps: Sequence[TaskStep], combine: Combine) -> np.ndarray:
    """v̄ (n_tasks, l, 2) by ``combine`` (e.g. ``nested``), conditional rows settled first."""
    if not any(step.conditional for step in steps):
        return combine(steps)
    kept = {k: np.zeros(s.rows, dtype=bool) for k, s in enumerate(steps) if s.conditional}
    return _settle(steps, combine, kept, combine(_with_rows(steps, kept)))


def _with_rows(steps: Sequence[TaskStep], kept: dict[int, np.ndarray]) -> list[TaskStep]:
    return [step.subset(kept[k]) if k in kept else step for k, step in enumerate(steps)]


def _settle(
    steps: Sequence[TaskStep], combine: Combine, kept: dict[int, np.ndarray], out: np.ndarray
) -> np.ndarray:
    """Add the released rows that the composition ``out`` does not open, and compose again,
    until every released row is opened by the lower-priority velocity it is composed with.

    Rows are only ever added (a kept row stays kept), so this ends within m passes; after
    ``SETTLE_PASSES`` every candidate row is kept (the paper's literal rule, always safe)."""
    for _ in range(SETTLE_PASSES):
        grown = False
        for k, rows in kept.items():
            need = rows | steps[k].needed(out[k + 1 :].sum(axis=0))
            grown |= bool((need != rows).any())
            kept[k] = need
        if not grown:
            return out
        out = combine(_with_rows(steps, kept))
    return combine(steps)


def nested(steps: Sequence[TaskStep]) -> np.ndarray:
    """v̄_k = N_1 … N_{k−1} v_k for every k, shape (n_tasks, l, 2)."""
    out = np.empty((len(steps), steps[0].size, 2))
    for k, step in enumerate(steps):
        out[k] = _through(step.velocity(), steps[:k])
    return out


def _through(v: np.ndarray, projectors: Sequence[TaskStep]) -> np.ndarray:
    """N_a … N_b v for the given steps a … b, applied right to left."""
    for step in reversed(projectors):
        v = step.project(v)
    return v


def compose_nested(steps: Sequence[TaskStep]) -> np.ndarray:
    """``compose(steps, nested)`` without repeating the products the two passes share.

    With one conditional task c, v̄_k = N_1 … N_{c−1} N_c w_k for k > c where
    w_k = N_{c+1} … N_{k−1} v_k does not depend on task c's rows: the first pass (task c
    released, N_c = I) and the second share every w_k, so both cost one nested pass.
    """
    conditional = [k for k, step in enumerate(steps) if step.conditional]
    if len(conditional) != 1:
        return compose(steps, nested)
    c = conditional[0]
    outer, below = steps[:c], steps[c + 1 :]
    inner = [_through(step.velocity(), below[:j]) for j, step in enumerate(below)]
    rest = sum(_through(w, outer) for w in inner) if inner else np.zeros((steps[0].size, 2))
    kept = steps[c].needed(rest)
    refined = steps[c].subset(kept)
    out = np.empty((len(steps), steps[0].size, 2))
    for k in range(c):
        out[k] = _through(steps[k].velocity(), steps[:k])
    out[c] = _through(refined.velocity(), outer)
    for j, w in enumerate(inner):
        out[c + 1 + j] = _through(refined.project(w), outer)
    return _settle(steps, nested, {c: kept}, out)


def augmented(steps: Sequence[TaskStep], damping: float) -> np.ndarray:
    """v̄_k = (I − J_A^# J_A) v_k with J_A the stack of J_1 … J_{k−1}, shape (n_tasks, l, 2)."""
    out = np.empty((len(steps), steps[0].size, 2))
    for k, step in enumerate(steps):
        v = step.velocity()
        if k == 0:
            out[k] = v
        elif k == 1:  # a stack of one task is the task itself
            out[k] = steps[0].project(v)
        else:
            out[k] = StackedProjector(steps[:k], damping).project(v)
    return out


class StackedProjector:
    """N v = v − J_Aᵀ (J_A J_Aᵀ + λ² I)^{-1} J_A v for the stacked Jacobian of several tasks."""

    def __init__(self, steps: Sequence[TaskStep], damping: float) -> None:
        size = steps[0].size
        self.shape = (size, 2)
        rows = sum(s.rows for s in steps)
        self._solve: Callable[[np.ndarray], np.ndarray] | None = None
        if rows == 0:
            return
        if 2 * size <= DENSE_AUGMENTED_MAX:
            self.jacobian = np.vstack([s.jacobian() for s in steps])
            gram = self.jacobian @ self.jacobian.T + damping**2 * np.eye(rows)
            self._solve = lambda y: np.linalg.solve(gram, y)
        else:
            from scipy import sparse
            from scipy.sparse.linalg import splu

            self.jacobian = _stacked_sparse(steps, rows)
            gram = self.jacobian @ self.jacobian.T + damping**2 * sparse.identity(rows)
            self._solve = splu(gram.tocsc(), permc_spec="COLAMD").solve

    def project(self, v: np.ndarray) -> np.ndarray:
        """N v for v of shape (l, 2)."""
        if self._solve is None:
            return v
        flat = v.reshape(-1)
        correction = self.jacobian.T @ self._solve(self.jacobian @ flat)
        return (flat - correction).reshape(self.shape)


def _stacked_sparse(steps: Sequence[TaskStep], rows: int) -> sparse.csr_matrix:
    """[J_1; …; J_k] as one CSR matrix built from the tasks' non-zeros in a single pass."""
    from scipy import sparse

    parts = [step.entries() for step in steps]
    offsets = np.cumsum([0] + [step.rows for step in steps[:-1]])
    r = np.concatenate([p[0] + o for p, o in zip(parts, offsets, strict=True)])
    c = np.concatenate([p[1] for p in parts])
    v = np.concatenate([p[2] for p in parts])
    return sparse.csr_matrix((v, (r, c)), shape=(rows, 2 * steps[0].size))
