"""Subpixel corners from the marker's four edges: profiles across each edge, a line per edge.

ArUco's quad (no refinement) lies 0–0.75 cell inside the marker's edges (1–2.7 px at the
corners, measured). For each of its edges, grey-level profiles are sampled across the edge at
``SAMPLES_ALONG`` points of its middle part (clear of the corners, where the other edge's blur
reaches), at ``DEPTHS`` depths over ``WINDOW_CELLS`` (d > 0 outward; a cell counted as at most
``WINDOW_CELL_MAX_PX``), bilinearly from the grey image converted to linear light,
L = (g / 255)^γ. The edge is where a profile rises through the level midway between the edge's
dark and light plateaus, by linear interpolation between depth samples (of several crossings,
the one nearest the window's middle). The plateaus are read off the edge's mean profile at
c ∓ w about its mean crossing c (a first crossing found with the profile's extremes as
plateaus), with w as large as the window allows. A straight line d = a + b τ is fitted to the
crossings along the edge (least squares, then again without the points more than
``OUTLIER_RMS`` × the rms residual off), and adjacent lines are intersected for the corners.

Why this is unbiased: a lens blurs the light, so across a straight edge L(d) = L_in +
(L_out − L_in) Φ((d − d₀)/σ), which crosses its mid-level exactly at the edge d₀ for any
symmetric blur σ; over a span symmetric about d₀ both plateaus fall short of the full levels by
the same amount, which leaves the mid-level where it is. The encoded grey g ∝ L^(1/γ) crosses
*its* mid-level on the dark side (by ≈ 0.45 σ at γ 2.2), so γ (``Vision.edge_gamma``) undoes the
encoding first; a wrong γ, or a camera that mixes encoded values (a demosaic after the gamma),
leaves a small offset that the calibration measures (``fitting.estimate_edge_bias``: −0.12 to
−0.2 px on the virtual cameras' sensor model, whatever the blur). One profile's crossing is
noisy (0.1–0.3 px on sensor frames); the line through ~20 of them averages that out: the
corners of blurred synthetic squares come out within 0.02 px, calibration rms 0.07–0.15 px.

A marker whose edge has too few crossings, too little contrast, or whose corner would move
more than ``MAX_SHIFT_CELLS`` keeps its quad as found.

Cost: a fixed 0.45–0.6 ms per call (numpy's per-call overhead, under the GIL) plus about
0.03 ms per marker (measured with 3–40 markers on a loaded 2-core machine); so
``refine_images`` refines several images' markers in one call.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import cv2
import numpy as np

SAMPLES_ALONG = 20  # profiles per edge
ALONG = (0.15, 0.85)  # the part of the edge profiled, as fractions of its length
# Profile depths (cells, + outward) about the quad's edge: ArUco's quad lies 0–0.75 cell inside
# the marker's edge (measured at 640×480 and 1280×960, σ 0.4–1.5 px), so the window reaches
# further out than in; it still holds enough of the black border and the white quiet zone for
# both plateaus.
WINDOW_CELLS = (-0.5, 1.0)
# A cell larger than this (a close or printed marker) scales the window as this many px: the
# quad is still within a few px of the edge, and the depth step stays ≤ 0.45 px.
WINDOW_CELL_MAX_PX = 6.0
DEPTHS = 21  # samples per profile
OUTLIER_RMS = 2.5  # crossings further off the first line (× its rms residual) are dropped
MIN_CONTRAST = 0.05  # linear light, of white
MIN_VALID = 0.5  # of an edge's profiles must cross
MAX_SHIFT_CELLS = 1.2  # a corner moving further is a failed refinement

_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])
_ALONG = np.linspace(*ALONG, SAMPLES_ALONG)
_DEPTH_CELLS = np.linspace(*WINDOW_CELLS, DEPTHS)
_MIDDLE = DEPTHS // 2
_FROM_MIDDLE = np.abs(np.arange(DEPTHS - 1) + 0.5 - _MIDDLE)  # each sample interval's


def linear_lut(gamma: float) -> np.ndarray:
    """Grey level 0…255 → linear light (g / 255)^γ, float32 (256,)."""
    return ((np.arange(256) / 255.0) ** gamma).astype(np.float32)


def refine_edges(gray: np.ndarray, quads: np.ndarray, cells: int, lut: np.ndarray) -> np.ndarray:
    """Quads (n, 4, 2) px refined from their edges (module docstring); others left as given.

    ``gray``: the uint8 grey image; ``cells``: the marker's side in cells (bits + 2 border);
    ``lut``: ``linear_lut(γ)``.
    """
    return refine_images([gray], [quads], cells, lut)[0]


def refine_images(
    grays: Sequence[np.ndarray], quads: Sequence[np.ndarray], cells: int, lut: np.ndarray
) -> list[np.ndarray]:
    """``refine_edges`` for several images at once (one quad array per image): the cost is
    mostly numpy's per-call overhead, paid here once for all of them.
    """
    counts = [len(q) for q in quads]
    if not any(counts):
        return list(quads)
    every = np.concatenate([np.asarray(q, dtype=float).reshape(-1, 4, 2) for q in quads])
    refined = _refine(grays, counts, every, cells, lut)
    ends = np.cumsum([0, *counts])
    return [refined[a:b] for a, b in pairwise(ends)]


def _refine(
    grays: Sequence[np.ndarray], counts: list[int], quads: np.ndarray, cells: int, lut: np.ndarray
) -> np.ndarray:
    """The quads (n, 4, 2) of all images, ``counts[i]`` of them in ``grays[i]``, refined."""
    start, tangent, normal, length = _edge_frames(quads)
    cell = length.sum(axis=1) / (4 * cells)  # (n,) px
    tau = _ALONG * length[..., None]  # (n, 4, K) px along each edge
    depth = _DEPTH_CELLS * np.minimum(cell, WINDOW_CELL_MAX_PX)[:, None]  # (n, M) px across
    x, y = (_grid(start[..., k], tau, tangent[..., k], depth, normal[..., k]) for k in (0, 1))
    ends = np.cumsum([0, *counts])
    profiles = np.concatenate(
        [
            _sample_linear(gray, x[a:b], y[a:b], lut)
            for gray, (a, b) in zip(grays, pairwise(ends), strict=True)
            if b > a
        ]
    )
    crossing, valid = _crossings(profiles, depth)
    offset, slope, fitted = _fit_lines(tau, crossing, valid)
    refined = _intersect(start + offset[..., None] * normal, tangent + slope[..., None] * normal)
    shift = np.sqrt(((refined - quads) ** 2).sum(axis=-1)).max(axis=1)
    ok = fitted.all(axis=1) & np.isfinite(shift) & (shift <= MAX_SHIFT_CELLS * cell)
    return np.where(ok[:, None, None], refined, quads)


def _grid(
    start: np.ndarray, tau: np.ndarray, tangent: np.ndarray, depth: np.ndarray, normal: np.ndarray
) -> np.ndarray:
    """One coordinate (float32, (n, 4, K, M) px) of the profile points start + τ t + d n: K
    points along each edge (τ, (n, 4, K)), M depths across it (d, (n, M))."""
    along = (start[..., None] + tau * tangent[..., None]).astype(np.float32)
    across = (depth[:, None, :] * normal[..., None]).astype(np.float32)
    return along[..., None] + across[:, :, None, :]


def _edge_frames(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per edge i (corner i → i+1): start, unit tangent, unit outward normal, length (px)."""
    edges = quads[:, _NEXT] - quads
    length = np.sqrt((edges * edges).sum(axis=-1))
    tangent = edges / np.maximum(length, 1e-9)[..., None]
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], axis=-1)
    x, y = quads[..., 0], quads[..., 1]
    area2 = np.sum(x * y[:, _NEXT] - x[:, _NEXT] * y, axis=-1)  # twice the signed area
    normal *= np.where(area2 < 0, -1.0, 1.0)[:, None, None]  # point them outward
    return quads, tangent, normal, length


def _sample_linear(gray: np.ndarray, x: np.ndarray, y: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """Bilinear samples of the linear-light image at points (x, y) (float32, (..., M)), pixel
    centres at integers, the border replicated; the four neighbours are linearised before they
    are interpolated. They are read by one ``cv2.remap`` (nearest) and linearised by
    ``cv2.LUT``: cheaper than linearising the frame, or than numpy's fancy indexing.
    """
    shape = x.shape
    x, y = x.reshape(-1, shape[-1]), y.reshape(-1, shape[-1])
    x0, y0 = np.floor(x), np.floor(y)
    map_x = np.concatenate([x0, x0 + 1, x0, x0 + 1])
    map_y = np.concatenate([y0, y0, y0 + 1, y0 + 1])
    nearest = cv2.remap(gray, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    v00, v10, v01, v11 = cv2.LUT(nearest, lut).reshape(4, *x.shape)
    fx, fy = x - x0, y - y0
    top = v00 + (v10 - v00) * fx
    bottom = v01 + (v11 - v01) * fx
    return (top + (bottom - top) * fy).reshape(shape)


def _crossings(profiles: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (px) where each profile (n, 4, K, M) rises through its edge's mid-level.

    ``depth`` (n, M): the samples' depths, evenly spaced. The edge's mean profile (over its K
    profiles) first crosses the level midway between its extremes in the window's inner half
    (dark) and outer half (light), at c; the plateaus are then the mean profile at c ∓ w with w
    as large as the window allows: a blurred edge seen over a symmetric span has its plateaus
    short of the full levels by the same amount, which leaves the mid-level right.
    Returns crossings (n, 4, K) and whether each exists.
    """
    mean = profiles.sum(axis=2) * (1 / SAMPLES_ALONG)  # (n, 4, M)
    dark, light = mean[..., :_MIDDLE].min(axis=-1), mean[..., _MIDDLE + 1 :].max(axis=-1)
    centre, found = _rise(mean, (dark + light) / 2)  # sample index, (n, 4)
    half = np.minimum(centre, DEPTHS - 1 - centre)
    dark, light = _at(mean, centre - half), _at(mean, centre + half)
    index, valid = _rise(profiles, ((dark + light) / 2)[..., None])
    valid &= (found & (light - dark >= MIN_CONTRAST))[..., None]
    step = depth[:, 1] - depth[:, 0]
    return depth[:, None, None, 0] + index * step[:, None, None], valid


def _rise(profiles: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fractional sample index (…) where each profile (…, M) rises through ``level`` (…),
    linearly interpolated; of several crossings the one nearest the window's middle. Also
    whether there is one."""
    s = profiles - level[..., None]
    rising = (s[..., :-1] < 0) & (s[..., 1:] >= 0)  # between samples j and j + 1
    j = np.argmin(np.where(rising, _FROM_MIDDLE, np.inf), axis=-1)
    at = np.arange(j.size).reshape(j.shape) * DEPTHS + j  # flat index of sample j
    lo, hi = s.ravel()[at], s.ravel()[at + 1]
    valid = (lo < 0) & (hi >= 0)  # none rises: argmin gave the first interval
    return j + (-lo / np.where(valid, hi - lo, 1.0)), valid


def _at(profiles: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Each profile (…, M) at a fractional sample index (…), linearly."""
    j = np.minimum(np.maximum(index, 0.0).astype(np.intp), DEPTHS - 2)
    at = np.arange(j.size).reshape(j.shape) * DEPTHS + j
    below, above = profiles.ravel()[at], profiles.ravel()[at + 1]
    return below + (above - below) * (index - j)


def _fit_lines(
    tau: np.ndarray, crossing: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Line d = a + b τ through each edge's crossings (n, 4, K): least squares, then refitted
    without the crossings off by more than ``OUTLIER_RMS`` × the rms residual (≥ 0.1 px).
    Returns a (px), b, and whether the edge had enough crossings (n, 4)."""
    crossing = np.where(valid, crossing, 0.0)  # an edge without crossings: no nan
    weight = valid.astype(float)
    a, b = _weighted_line(crossing, weight)
    residual = np.abs(crossing - a[..., None] - b[..., None] * _ALONG)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt((weight * residual**2).sum(axis=-1) / weight.sum(axis=-1))
    weight *= residual <= np.maximum(OUTLIER_RMS * rms, 0.1)[..., None]
    a, b = _weighted_line(crossing, weight)
    fitted = weight.sum(axis=-1) >= MIN_VALID * SAMPLES_ALONG
    return a, b / tau[..., -1] * _ALONG[-1], fitted & np.isfinite(a) & np.isfinite(b)


_POWERS = np.stack([np.ones_like(_ALONG), _ALONG, _ALONG**2], axis=1)  # (K, 3): 1, u, u²


def _weighted_line(d: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of d ≈ a + b u over the last axis, u the profiles' fractions
    along the edge (``_ALONG``, the same for every edge): from the moments Σw, Σwu, Σwu², Σwd,
    Σwud (two matrix products), b = (Σw Σwud − Σwu Σwd) / (Σw Σwu² − (Σwu)²),
    a = (Σwd − b Σwu) / Σw; nan where degenerate."""
    moments = weight @ _POWERS  # (…, 3)
    sw, su, suu = moments[..., 0], moments[..., 1], moments[..., 2]
    moments = (weight * d) @ _POWERS[:, :2]
    sd, sud = moments[..., 0], moments[..., 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        b = (sw * sud - su * sd) / (sw * suu - su * su)
        a = (sd - b * su) / sw
    return a, b


def _intersect(point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Corner i where edge line i−1 meets edge line i (lines p + s v, (n, 4, 2) each).

    Solves p₁ + s v₁ = p₂ + t v₂ for s by Cramer's rule: s = ((p₂ − p₁) × v₂) / (v₁ × v₂).
    """
    p1, v1 = point[:, _PREV], direction[:, _PREV]
    p2, v2 = point, direction
    diff = p2 - p1
    cross = v1[..., 0] * v2[..., 1] - v1[..., 1] * v2[..., 0]
    numerator = diff[..., 0] * v2[..., 1] - diff[..., 1] * v2[..., 0]
    s = numerator / np.where(cross == 0, np.nan, cross)  # parallel edges: no corner (nan)
    return p1 + s[..., None] * v1
