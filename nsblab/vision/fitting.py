"""Fitting a camera's projection P to reference markers seen in one image.

The method (DLT + LO-RANSAC over markers + LM without intrinsics, PnP + LM with them) and the
errors reported are described in ``nsblab.vision.calibration``.

Lens check: a DLT fitted to a lensed image hides the lens — RANSAC drops the outer markers as
outliers and the rms of the rest looks harmless (0.6–0.8 px with k1 = −0.045, 9 of 20 markers
kept). So P is refitted on *all* seen markers with one radial term about the image centre c,
    u_d = c + (u − c)(1 + k ρ²),   ρ = |u − c| / (half the image diagonal),
robustly (soft-L1, 1 px scale: one misplaced marker cannot pose as a lens). k × half-diagonal is
the radial displacement at the image corners (px): ≤ 0.2 px without a lens, 6 px for k1 = −0.01,
26 px for k1 = −0.045. A lens is evident when it exceeds ``LENS_EVIDENT_PX`` and
``LENS_SIGNIFICANCE`` standard errors (from the fit's Jacobian): with only 4–6 markers seen the
term is loosely determined (± 2–7 px measured) and must not pass for a lens, while real ones
stand 20–100 standard errors out. An evident lens without intrinsics is refused (``LensError``)
unless forced; with intrinsics it only warns that they do not fit. Markers too few to rule out
a lens of twice the threshold are a warning.

Corner bias: the refined corners' edges may lie inside the true ones by δ px, and δ depends on
the refinement, the blur, the gamma and the marker's size. The reference markers' known size
measures it: δ̂ minimises the reprojection rms of P refitted (DLT + LM, or PnP + LM) to the
inliers' corners with every edge moved out by δ (``estimate_edge_bias``; golden-section search
on [−1, 2] px). Measured on the virtual cameras' sensor frames: with the contour refinement
8 cm references at σ 1.0 px give δ̂ ≈ 1.0 px and the rms falls from 0.7–0.9 px (δ = 0.5) to
0.3 px, 4 cm references δ̂ ≈ 0.5–0.6 px; with the edges refinement δ̂ is −0.12 to −0.2 px at
σ 0.4–1.5 px and the rms 0.07–0.14 px.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from nsblab.camera_model import camera_matrix
from nsblab.config.schema import Intrinsics, Vision
from nsblab.vision.calibration import CalibrationError, CameraCalibration, LensError
from nsblab.vision.detect import (
    DEFAULT_EDGE_BIAS_PX,
    MarkerDetection,
    MarkerDetector,
    offset_edges,
    undistort,
)
from nsblab.vision.reference import ReferenceMarker

LOOSE = 4.0  # RANSAC: a sample's model proposes inliers within LOOSE × the inlier threshold
LENS_EVIDENT_PX = 2.0  # radial displacement at the image corners that counts as a lens
LENS_SIGNIFICANCE = 4.0  # ... and by this many standard errors
RINGS = (("inner", 0.0, 0.35), ("middle", 0.35, 0.6), ("outer", 0.6, math.inf))  # ρ bounds


def fit_calibration(
    camera_id: str,
    image_size: tuple[int, int],
    detections: list[MarkerDetection],
    reference: list[ReferenceMarker],
    intrinsics: Intrinsics | None = None,
    inlier_px: float = 2.0,
    seed: int = 0,
    force: bool = False,
    lens_threshold_px: float = LENS_EVIDENT_PX,
    start_inliers: list[int] | None = None,
) -> CameraCalibration:
    """P from detected reference markers (corners already undistorted if intrinsics are given).

    Raises ``LensError`` when the markers show a lens (module docstring) and no intrinsics are
    given, unless ``force``: then the calibration is kept with a warning. ``start_inliers``
    (markers that fitted an earlier DLT) skips the RANSAC.
    """
    by_id = {m.id: m for m in reference}
    seen: dict[int, MarkerDetection] = {}
    for d in detections:
        if d.marker_id in by_id:
            if d.marker_id in seen:
                raise CalibrationError(f"reference marker {d.marker_id} seen twice in the image")
            seen[d.marker_id] = d
    ids = sorted(seen)
    not_seen = sorted(set(by_id) - set(ids))
    if len(ids) < (2 if intrinsics else 3):
        raise CalibrationError(
            f"camera {camera_id}: only {len(ids)} reference marker(s) seen {ids}; need at least "
            f"{2 if intrinsics else 3} (not seen: {not_seen})"
        )
    world = {i: by_id[i].corners() for i in ids}
    image = {i: seen[i].corners for i in ids}
    if intrinsics is None:
        _require_heights(camera_id, [by_id[i].z for i in ids])
        projection, inliers = _fit_dlt(ids, world, image, inlier_px, seed, start_inliers)
        method = "dlt-ransac+lm"
    else:
        projection, inliers = _fit_pnp(ids, world, image, intrinsics, inlier_px)
        method = "pnp-ransac+lm"
    calibration = CameraCalibration(
        camera_id=camera_id,
        image_size=image_size,
        projection=projection,
        intrinsics=intrinsics,
        method=method,
        markers_used=inliers,
        outliers=sorted(set(ids) - set(inliers)),
        not_seen=not_seen,
    )
    _measure_errors(calibration, inliers, world, image)
    check = radial_check(
        projection,
        np.vstack([world[i] for i in ids]),
        np.vstack([image[i] for i in ids]),
        image_size,
    )
    calibration.residuals = residual_regions(calibration, inliers, world, image)
    calibration.residuals["radial_px_at_corner"] = round(check.displacement_px, 3)
    calibration.residuals["radial_px_standard_error"] = round(check.standard_error_px, 3)
    calibration.residuals["all_markers_rms_px"] = {
        "plain": round(check.rms_plain, 4),
        "with_radial_term": round(check.rms_radial, 4),
    }
    _judge_lens(calibration, check, len(ids), lens_threshold_px, force)
    return calibration


@dataclass(frozen=True)
class LensCheck:
    """Radial displacement at the image corners and its standard error (px), and the rms
    without and with the radial term (px)."""

    displacement_px: float
    rms_plain: float
    rms_radial: float
    standard_error_px: float = 0.0


def radial_check(
    projection: np.ndarray, xyz: np.ndarray, uv: np.ndarray, image_size: tuple[int, int]
) -> LensCheck:
    """P refitted to all corners (n, 3) → (n, 2) without and with a radial term (module doc).

    Both fits run through the same robust optimiser, so the difference in rms is the lens's and
    not the optimisers'.
    """
    centre = (np.asarray(image_size, dtype=float) - 1) / 2
    half = math.hypot(*image_size) / 2

    def residuals(v: np.ndarray, radial: bool) -> np.ndarray:
        p, k = v[:12].reshape(3, 4), (v[12] if radial else 0.0)
        u = project(p, xyz)
        rho2 = (((u - centre) / half) ** 2).sum(axis=1, keepdims=True)
        distorted = centre + (u - centre) * (1 + k * rho2)
        return np.concatenate([(distorted - uv).ravel(), [np.linalg.norm(v[:12]) - 1.0]])

    p0 = projection.ravel() / np.linalg.norm(projection)
    fits = []
    for radial in (False, True):
        start = np.append(p0, 0.0) if radial else p0
        result = least_squares(residuals, start, args=(radial,), loss="soft_l1", f_scale=1.0)
        fits.append(result)
    rms = [_robust_rms(r.fun[:-1]) for r in fits]
    radial = fits[1]
    dof = max(radial.fun.size - radial.x.size, 1)
    covariance = np.linalg.pinv(radial.jac.T @ radial.jac) * float(radial.fun @ radial.fun) / dof
    se = math.sqrt(max(float(covariance[12, 12]), 0.0)) * half
    return LensCheck(float(radial.x[12] * half), rms[0], rms[1], se)


def _robust_rms(residuals: np.ndarray) -> float:
    """rms of the corner distances within 3 px (a misplaced marker would swamp it)."""
    d = np.linalg.norm(residuals.reshape(-1, 2), axis=1)
    kept = d[d <= 3.0]
    return float(np.sqrt(np.mean(kept**2))) if kept.size else float("inf")


def residual_regions(
    calibration: CameraCalibration,
    inliers: list[int],
    world: dict[int, np.ndarray],
    image: dict[int, np.ndarray],
) -> dict:
    """The inlier corners' reprojection errors by ring (ρ) and by image quadrant, for the file."""
    uv = np.vstack([image[i] for i in inliers])
    error = np.linalg.norm(np.vstack([calibration.project(world[i]) for i in inliers]) - uv, axis=1)
    w, h = calibration.image_size
    centre = (np.array([w, h], dtype=float) - 1) / 2
    rho = np.linalg.norm(uv - centre, axis=1) / (math.hypot(w, h) / 2)
    rings = {name: _stats(error[(rho >= lo) & (rho < hi)]) for name, lo, hi in RINGS}
    left, top = uv[:, 0] < centre[0], uv[:, 1] < centre[1]
    quadrants = {
        "tl": _stats(error[left & top]),
        "tr": _stats(error[~left & top]),
        "bl": _stats(error[left & ~top]),
        "br": _stats(error[~left & ~top]),
    }
    return {"rings": rings, "quadrants": quadrants}


def _stats(error: np.ndarray) -> dict:
    if error.size == 0:
        return {"rms_px": None, "max_px": None, "corners": 0}
    return {
        "rms_px": round(float(np.sqrt(np.mean(error**2))), 4),
        "max_px": round(float(error.max()), 4),
        "corners": int(error.size),
    }


def _judge_lens(
    calibration: CameraCalibration, check: LensCheck, seen: int, threshold_px: float, force: bool
) -> None:
    """Refuse (or, forced, warn about) a lens the calibration has no intrinsics for."""
    camera = calibration.camera_id
    size, se = abs(check.displacement_px), check.standard_error_px
    hidden = LENS_SIGNIFICANCE * se  # a lens smaller than this would not stand out
    if hidden > 2 * threshold_px and size <= threshold_px + hidden:
        calibration.warnings.append(
            f"camera {camera}: {seen} reference markers cannot show whether there is a lens "
            f"(radial {check.displacement_px:+.1f} ± {se:.1f} px at the image corners): spread "
            "more of them towards the image corners"
        )
        return
    if size <= threshold_px or size <= LENS_SIGNIFICANCE * se:
        return
    if calibration.intrinsics is not None:
        calibration.warnings.append(
            f"camera {camera}: the undistorted reference markers still show lens distortion "
            f"({abs(check.displacement_px):.0f} px at the image corners): the configured "
            "intrinsics do not fit this lens"
        )
        return
    message = (
        f"camera {camera}: the reference markers show lens distortion "
        f"({abs(check.displacement_px):.0f} px at the image corners; {len(calibration.outliers)} "
        f"of {seen} markers would be dropped) and no intrinsics are configured: run nsblab "
        f"calibrate with --charuco IMG… or set cameras[{camera}].intrinsics "
        "(or --force to keep it anyway)"
    )
    if not force:
        raise LensError(message)
    calibration.warnings.append(message.replace(" (or --force to keep it anyway)", "; forced"))


def _require_heights(camera_id: str, heights: list[float]) -> None:
    if max(heights) - min(heights) < 0.005:
        raise CalibrationError(
            f"camera {camera_id}: every reference marker seen is at z = {heights[0]:.3f} m; "
            "without intrinsics the mapping for other heights is unknown. Put some reference "
            "markers at a second height (e.g. the robots' marker height) or give the camera's "
            "intrinsics"
        )


def _fit_dlt(
    ids: list[int],
    world: dict[int, np.ndarray],
    image: dict[int, np.ndarray],
    inlier_px: float,
    seed: int,
    start_inliers: list[int] | None = None,
) -> tuple[np.ndarray, list[int]]:
    """LO-RANSAC over markers around the DLT (unless ``start_inliers`` are known), then LM on
    the inliers.

    A 3-marker DLT is poorly conditioned (its depth comes from a few pixels of parallax), so
    each sample's model only *proposes* inliers within a loose ``LOOSE × inlier_px``; the DLT
    of all those proposed inliers is then scored with the strict threshold (the local
    optimisation step of LO-RANSAC, Chum et al. 2003).
    """

    xyz_all = np.stack([world[i] for i in ids])  # (n, 4, 3)
    uv_all = np.stack([image[i] for i in ids])  # (n, 4, 2)

    def fit(markers: list[int]) -> np.ndarray | None:
        return dlt(np.vstack([world[i] for i in markers]), np.vstack([image[i] for i in markers]))

    def errors(p: np.ndarray) -> np.ndarray:
        """Largest corner reprojection error of every marker (px)."""
        uv = project(p, xyz_all.reshape(-1, 3)).reshape(uv_all.shape)
        return np.linalg.norm(uv - uv_all, axis=2).max(axis=1)

    def inliers_of(p: np.ndarray, threshold: float) -> list[int]:
        return [i for i, e in zip(ids, errors(p), strict=True) if e <= threshold]

    def ransac() -> list[int]:
        """The largest set of markers that fit one DLT within ``inlier_px``."""
        best: tuple[int, float, list[int]] | None = None
        tried: set[tuple[int, ...]] = set()
        for sample in _samples(ids, 3, seed):
            if len({round(float(world[i][0, 2]), 4) for i in sample}) < 2:
                continue  # three coplanar markers cannot fix P
            p = fit(list(sample))
            proposed = [] if p is None else inliers_of(p, LOOSE * inlier_px)
            if len(proposed) < 3 or tuple(proposed) in tried:
                continue
            tried.add(tuple(proposed))
            p = fit(proposed)
            if p is None:
                continue
            e = errors(p)
            inliers = [i for i, err in zip(ids, e, strict=True) if err <= inlier_px]
            score = (len(inliers), -float(e[e <= inlier_px].sum()))
            if best is None or score > best[:2]:
                best = (*score, inliers)
        if best is None or len(best[2]) < 3:
            raise CalibrationError(
                "reference markers disagree: no three fit one camera within "
                f"{inlier_px} px (check their positions, heights and sizes in REF)"
            )
        return best[2]

    known = [i for i in start_inliers or [] if i in world]
    inliers = known if len(known) >= 3 else ransac()

    for _ in range(5):  # refine, then re-decide the inliers with the refined P, until stable
        xyz = np.vstack([world[i] for i in inliers])
        uv = np.vstack([image[i] for i in inliers])
        p = refine_projection(dlt(xyz, uv), xyz, uv)
        updated = inliers_of(p, inlier_px)
        if updated == inliers or len(updated) < 3:
            break
        inliers = updated
    _require_heights("(inliers)", [float(world[i][0, 2]) for i in inliers])
    return p, inliers


def _samples(ids: list[int], k: int, seed: int, limit: int = 600) -> list[tuple[int, ...]]:
    if math.comb(len(ids), k) <= limit:
        return list(itertools.combinations(ids, k))
    rng = np.random.default_rng(seed)
    return [tuple(rng.choice(ids, size=k, replace=False)) for _ in range(limit)]


def _max_error(p: np.ndarray, xyz: np.ndarray, uv: np.ndarray) -> float:
    return float(np.linalg.norm(project(p, xyz) - uv, axis=1).max())


def project(p: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    h = np.column_stack([xyz, np.ones(len(xyz))]) @ p.T
    return h[:, :2] / h[:, 2:]


def dlt(xyz: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """Direct linear transform for P (3×4) from ≥ 6 non-coplanar points, Hartley-normalised."""
    t_img = _normaliser(uv)
    t_obj = _normaliser(xyz)
    xn = _apply(t_obj, xyz)
    un = _apply(t_img, uv)
    n = len(xyz)
    xh = np.column_stack([xn, np.ones(n)])
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = xh
    a[0::2, 8:12] = -un[:, :1] * xh
    a[1::2, 4:8] = xh
    a[1::2, 8:12] = -un[:, 1:] * xh
    _, s, vt = np.linalg.svd(a)
    if s[-2] < 1e-9 * s[0]:
        return None  # the points do not fix P (coplanar or too few)
    p = np.linalg.inv(t_img) @ vt[-1].reshape(3, 4) @ t_obj
    return p / np.linalg.norm(p)


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Similarity taking points to zero mean and RMS distance √d (Hartley)."""
    d = points.shape[1]
    mean = points.mean(axis=0)
    rms = np.sqrt(((points - mean) ** 2).sum(axis=1).mean()) or 1.0
    s = math.sqrt(d) / rms
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * mean
    return t


def _apply(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points * t[0, 0] + t[:-1, -1]


def refine_projection(p0: np.ndarray | None, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """P minimising the corner reprojection error (LM), with ‖P‖ = 1 fixing the scale."""
    if p0 is None:
        raise CalibrationError("reference markers do not determine the camera (degenerate layout)")

    def residuals(v: np.ndarray) -> np.ndarray:
        p = v.reshape(3, 4)
        return np.concatenate([(project(p, xyz) - uv).ravel(), [np.linalg.norm(v) - 1.0]])

    result = least_squares(residuals, p0.ravel(), method="lm", xtol=1e-12, ftol=1e-12)
    p = result.x.reshape(3, 4)
    return p / np.linalg.norm(p)


def _fit_pnp(
    ids: list[int],
    world: dict[int, np.ndarray],
    image: dict[int, np.ndarray],
    intrinsics: Intrinsics,
    inlier_px: float,
) -> tuple[np.ndarray, list[int]]:
    """P = K [R | t] by PnP with RANSAC on undistorted corners, then LM."""
    k, _ = camera_matrix(intrinsics)
    xyz = np.vstack([world[i] for i in ids])
    uv = np.vstack([image[i] for i in ids])
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        xyz, uv, k, None, reprojectionError=inlier_px, iterationsCount=500, confidence=0.999
    )
    if not ok:
        raise CalibrationError("PnP found no camera pose that fits the reference markers")
    p = _kRt(k, rvec, tvec)
    inliers = [i for i in ids if _max_error(p, world[i], image[i]) <= inlier_px]
    if len(inliers) < 2:
        raise CalibrationError(
            f"only {len(inliers)} reference marker(s) fit the camera within {inlier_px} px"
        )
    xyz = np.vstack([world[i] for i in inliers])
    uv = np.vstack([image[i] for i in inliers])
    rvec, tvec = cv2.solvePnPRefineLM(xyz, uv, k, None, rvec, tvec)
    p = _kRt(k, rvec, tvec)
    inliers = [i for i in ids if _max_error(p, world[i], image[i]) <= inlier_px]
    return p / np.linalg.norm(p), inliers


def _kRt(k: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    r, _ = cv2.Rodrigues(rvec)
    return k @ np.column_stack([r, np.asarray(tvec, dtype=float).reshape(3)])


def _measure_errors(
    calibration: CameraCalibration,
    inliers: list[int],
    world: dict[int, np.ndarray],
    image: dict[int, np.ndarray],
) -> None:
    px = np.concatenate(
        [np.linalg.norm(calibration.project(world[i]) - image[i], axis=1) for i in inliers]
    )
    mm = np.concatenate(
        [
            1000
            * np.linalg.norm(
                calibration.to_plane(image[i], float(world[i][0, 2])) - world[i][:, :2], axis=1
            )
            for i in inliers
        ]
    )
    calibration.rms_px = float(np.sqrt(np.mean(px**2)))
    calibration.max_px = float(px.max())
    calibration.rms_mm = float(np.sqrt(np.mean(mm**2)))
    calibration.max_mm = float(mm.max())


EDGE_BIAS_RANGE_PX = (-1.0, 2.0)


def estimate_edge_bias(
    inliers: list[int],
    world: dict[int, np.ndarray],
    raw: dict[int, np.ndarray],
    intrinsics: Intrinsics | None,
    tolerance_px: float = 0.01,
) -> float:
    """δ̂ (px): the edge offset minimising the reprojection rms on the inliers (module docstring).

    ``raw``: each marker's contour corners as detected, no offset, not undistorted.
    """
    xyz = np.vstack([world[i] for i in inliers])

    def rms(delta: float) -> float:
        uv = undistort(offset_edges(np.stack([raw[i] for i in inliers]), delta), intrinsics)
        uv = uv.reshape(-1, 2)
        try:
            if intrinsics is None:
                p = refine_projection(dlt(xyz, uv), xyz, uv)
            else:
                p = _pnp_refined(xyz, uv, intrinsics)
        except (CalibrationError, cv2.error, np.linalg.LinAlgError):
            return math.inf  # some δ make the fit degenerate
        error = np.linalg.norm(project(p, xyz) - uv, axis=1)
        return float(np.sqrt(np.mean(error**2))) if np.all(np.isfinite(error)) else math.inf

    return _golden_section(rms, *EDGE_BIAS_RANGE_PX, tolerance_px)


def _golden_section(f, lo: float, hi: float, tolerance: float) -> float:
    """The minimum of a unimodal f on [lo, hi], to within ``tolerance``."""
    ratio = (math.sqrt(5) - 1) / 2
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = f(a), f(b)
    while hi - lo > tolerance:
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = f(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = f(b)
    return (lo + hi) / 2


def _pnp_refined(xyz: np.ndarray, uv: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """P = K [R | t] by iterative PnP + LM on undistorted points (all of them inliers)."""
    k, _ = camera_matrix(intrinsics)
    ok, rvec, tvec = cv2.solvePnP(xyz, uv, k, None)
    if not ok:
        raise CalibrationError("PnP found no camera pose")
    rvec, tvec = cv2.solvePnPRefineLM(xyz, uv, k, None, rvec, tvec)
    return _kRt(k, rvec, tvec)


def calibrate_image(
    image: np.ndarray,
    reference: list[ReferenceMarker],
    vision: Vision,
    camera_id: str,
    intrinsics: Intrinsics | None = None,
    inlier_px: float = 2.0,
    force: bool = False,
    lens_threshold_px: float = LENS_EVIDENT_PX,
) -> CameraCalibration:
    """Detect the reference markers in one image and fit the camera (``fit_calibration``).

    With the contour or edges refinement the corner bias is measured first
    (``estimate_edge_bias``) on the inliers of a fit with the refinement's default offset
    (``DEFAULT_EDGE_BIAS_PX``), then the camera is fitted with it.
    """
    found = MarkerDetector(vision, None, edge_bias_px=0.0).detect(image)  # raw, as detected
    height, width = image.shape[:2]

    def fit(delta: float, **options) -> CameraCalibration:
        corners = [undistort(offset_edges(d.corners, delta), intrinsics) for d in found]
        detections = [MarkerDetection(d.marker_id, c) for d, c in zip(found, corners, strict=True)]
        return fit_calibration(
            camera_id, (width, height), detections, reference, intrinsics, inlier_px, **options
        )

    refinement = vision.corner_refinement
    if refinement not in DEFAULT_EDGE_BIAS_PX:
        calibration = fit(0.0, force=force, lens_threshold_px=lens_threshold_px)
        calibration.edge_bias_px = 0.0
        calibration.corner_refinement = refinement
        return calibration
    first = fit(DEFAULT_EDGE_BIAS_PX[refinement], force=True)
    world = {m.id: m.corners() for m in reference}
    raw = {d.marker_id: d.corners for d in found}
    delta = estimate_edge_bias(first.markers_used, world, raw, intrinsics)
    calibration = fit(
        delta, force=force, lens_threshold_px=lens_threshold_px, start_inliers=first.markers_used
    )
    calibration.edge_bias_px = delta
    calibration.corner_refinement = vision.corner_refinement
    return calibration
