"""Camera calibration from one image of reference markers at known floor positions.

What is estimated, and why
--------------------------
A pinhole camera maps a floor-frame point X = (x, y, z) to the image through a 3×4 projection
matrix P:  λ (u, v, 1)ᵀ = P (x, y, z, 1)ᵀ.  Restricted to the horizontal plane at height h, this
is a homography  G_h = [p₁  p₂  h·p₃ + p₄]  from (x, y, 1) to the image, so the image→plane
mapping H_h = G_h⁻¹ *depends on h*: a marker 5 cm above the floor, mapped with the floor's
homography, lands up to ~2 cm off (the parallax h/Z_cam · its distance from the nadir). So we
estimate the whole P, and map every feature with the homography of its own height — robot
markers at ``marker_height_m``, the target disc at ``target.height_m``.

Method (one image; the reference markers' heights z must vary, e.g. some on the floor and
some on blocks at the robots' marker height):

1. Detect the reference markers; each gives 4 corner correspondences (corner floor positions
   from the marker's centre, size and direction).
2. RANSAC over markers: the DLT (Hartley-normalised) of P from three markers at a time, a marker
   an inlier if all its corners reproject within ``inlier_px``. A misplaced or misread reference
   marker is thus rejected as a whole.
3. Levenberg–Marquardt refinement of the reprojection error over all inlier corners.

When the camera's intrinsics are known (config ``intrinsics`` or ChArUco images), P = K [R | t]
is found instead by ``solvePnPRansac`` + LM on the undistorted corners; that also works when all
reference markers lie in one plane. Without intrinsics, coplanar references are refused: one
plane's homography says nothing about other heights.

The reported error: corner reprojection (px, rms and max) and the corners mapped back onto their
own plane against their known positions (mm, rms and max).

Marker direction convention (``nsblab.camera_model``, shared with the virtual cameras): a
marker's *direction* φ is the floor angle of its "up" vector, from the middle of its bottom edge
to the middle of its top edge; ArUco's corner order is top-left, top-right, bottom-right,
bottom-left of the marker.
"""

from __future__ import annotations

import datetime
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.optimize import least_squares

from nsblab.camera_model import aruco_dictionary, camera_matrix, marker_corners
from nsblab.config.schema import Intrinsics, Lab, Vision
from nsblab.errors import UserError
from nsblab.vision.detect import MarkerDetection, MarkerDetector

FORMAT = "nsblab-camera-calibration/1"
LOOSE = 4.0  # RANSAC: a sample's model proposes inliers within LOOSE × the inlier threshold


# --- reference markers ----------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceMarker:
    """A marker at a known place: centre (m), face height z (m), side (m), direction φ (rad)."""

    id: int
    x: float
    y: float
    z: float
    size: float
    direction: float = math.pi / 2  # up along +y: the marker reads upright in a top view

    def corners(self) -> np.ndarray:
        """Floor positions of the four corners in ArUco order, shape (4, 3)."""
        return marker_corners(self.x, self.y, self.z, self.direction, self.size)


def load_reference(path: str | Path, default_size: float | None = None) -> list[ReferenceMarker]:
    """A REF file: a YAML list of ``{id, x, y, z}`` (m), optional ``size`` (m) and ``direction``
    (rad) per marker; or a mapping ``{marker_size_m: S, markers: [...]}``."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read the reference file: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: the reference file is not valid YAML") from exc
    if isinstance(data, dict):
        default_size = data.get("marker_size_m", default_size)
        data = data.get("markers")
    if not isinstance(data, list) or not data:
        raise UserError(f"{path}: expected a list of reference markers {{id, x, y, z}}")
    markers = [_reference_entry(path, k, entry, default_size) for k, entry in enumerate(data)]
    ids = [m.id for m in markers]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise UserError(f"{path}: reference marker id(s) listed twice: {repeated}")
    return markers


def _reference_entry(
    path: Path, k: int, entry: object, default_size: float | None
) -> ReferenceMarker:
    where = f"{path}: markers[{k}]"
    if not isinstance(entry, dict):
        raise UserError(f"{where}: expected a mapping {{id, x, y, z}}")
    missing = [key for key in ("id", "x", "y", "z") if key not in entry]
    if missing:
        raise UserError(f"{where}: missing {', '.join(missing)}")
    unknown = sorted(set(entry) - {"id", "x", "y", "z", "size", "direction"})
    if unknown:
        raise UserError(f"{where}: unknown key(s) {unknown}")
    size = entry.get("size", default_size)
    if size is None:
        raise UserError(f"{where}: no marker size (give size, or marker_size_m at the top)")
    try:
        marker = ReferenceMarker(
            id=int(entry["id"]),
            x=float(entry["x"]),
            y=float(entry["y"]),
            z=float(entry["z"]),
            size=float(size),
            direction=float(entry.get("direction", math.pi / 2)),
        )
    except (TypeError, ValueError):
        raise UserError(f"{where}: id, x, y, z, size and direction must be numbers") from None
    if marker.size <= 0 or not all(map(math.isfinite, (marker.x, marker.y, marker.z))):
        raise UserError(f"{where}: size must be positive and x, y, z finite")
    return marker


def save_reference(path: str | Path, markers: list[ReferenceMarker]) -> None:
    rows = [
        {"id": m.id, "x": m.x, "y": m.y, "z": m.z, "size": m.size, "direction": m.direction}
        for m in markers
    ]
    Path(path).write_text(yaml.safe_dump(rows, sort_keys=False), encoding="utf-8")


# --- the calibration ------------------------------------------------------------------------


@dataclass
class CameraCalibration:
    """A camera's projection P (floor metres → undistorted pixels) and how well it fits."""

    camera_id: str
    image_size: tuple[int, int]  # (width, height) px
    projection: np.ndarray  # P, (3, 4)
    intrinsics: Intrinsics | None = None  # corners are undistorted with these before P applies
    method: str = "dlt"
    rms_px: float = 0.0
    max_px: float = 0.0
    rms_mm: float = 0.0
    max_mm: float = 0.0
    markers_used: list[int] = field(default_factory=list)
    outliers: list[int] = field(default_factory=list)
    not_seen: list[int] = field(default_factory=list)
    source: dict[str, str] = field(default_factory=dict)
    _plane_cache: dict[float, np.ndarray] = field(default_factory=dict, repr=False)

    def plane_to_image(self, z: float) -> np.ndarray:
        """G_z: (x, y, 1) on the plane at height z → image, G_z = [p₁ p₂ z·p₃ + p₄]."""
        p = self.projection
        return np.column_stack([p[:, 0], p[:, 1], z * p[:, 2] + p[:, 3]])

    def image_to_plane(self, z: float) -> np.ndarray:
        """H_z = G_z⁻¹: undistorted image points → floor (x, y) on the plane at height z."""
        key = round(float(z), 9)
        h = self._plane_cache.get(key)
        if h is None:
            h = np.linalg.inv(self.plane_to_image(key))
            self._plane_cache[key] = h
        return h

    def to_plane(self, points_px: np.ndarray, z: float) -> np.ndarray:
        """Image points (n, 2) → their floor positions (n, 2) on the plane at height z (m)."""
        return apply_homography(self.image_to_plane(z), points_px)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Floor points (n, 3) → undistorted image points (n, 2)."""
        xyz = np.atleast_2d(xyz)
        h = np.column_stack([xyz, np.ones(len(xyz))]) @ self.projection.T
        return h[:, :2] / h[:, 2:]

    @property
    def camera_centre(self) -> np.ndarray:
        """The optical centre (m): the null vector of P."""
        _, _, vt = np.linalg.svd(self.projection)
        c = vt[-1]
        return c[:3] / c[3]

    def metres_per_pixel(self, z: float, at: tuple[float, float] | None = None) -> float:
        """Floor size of one pixel at image point ``at`` (default: the centre), on the plane at
        height z (m/px; the square root of the pixel's floor area)."""
        w, h = self.image_size
        u, v = at if at is not None else (w / 2, h / 2)
        xy = self.to_plane(np.array([[u, v], [u + 1, v], [u, v + 1]]), z)
        (ax, ay), (bx, by) = xy[1] - xy[0], xy[2] - xy[0]
        return float(np.sqrt(abs(ax * by - ay * bx)))

    # --- file ------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        h0 = self.image_to_plane(0.0)
        return {
            "format": FORMAT,
            "camera": self.camera_id,
            "image_size": list(self.image_size),
            "method": self.method,
            "projection": _rows(self.projection / np.linalg.norm(self.projection)),
            "homography_floor": _rows(h0 / h0[2, 2]),
            "camera_centre_m": [round(float(v), 6) for v in self.camera_centre],
            "intrinsics": None if self.intrinsics is None else self.intrinsics.model_dump(),
            "reprojection_error": {
                "rms_px": round(self.rms_px, 4),
                "max_px": round(self.max_px, 4),
                "rms_mm": round(self.rms_mm, 4),
                "max_mm": round(self.max_mm, 4),
            },
            "markers": {
                "used": self.markers_used,
                "outliers": self.outliers,
                "not_seen": self.not_seen,
            },
            "source": self.source,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = "# Written by `nsblab calibrate`: P maps floor (x, y, z, 1) in metres to pixels.\n"
        path.write_text(
            text + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None),
            encoding="utf-8",
        )

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise UserError(f"{path}: cannot read the calibration: {exc.strerror or exc}") from exc
        except yaml.YAMLError:
            raise UserError(f"{path}: the calibration is not valid YAML") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise UserError(f"{path}: not an nsblab camera calibration (format: {FORMAT})")
        return cls._from_dict(path, data)

    @classmethod
    def _from_dict(cls, path: Path, data: dict) -> CameraCalibration:
        def need(key: str) -> object:
            if key not in data:
                raise UserError(f"{path}: missing field {key}")
            return data[key]

        try:
            projection = np.array(need("projection"), dtype=float)
            size = tuple(int(v) for v in need("image_size"))  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise UserError(f"{path}: projection and image_size must be numbers") from None
        if projection.shape != (3, 4) or not np.all(np.isfinite(projection)):
            raise UserError(f"{path}: projection must be a finite 3×4 matrix")
        if len(size) != 2 or min(size) <= 0:
            raise UserError(f"{path}: image_size must be [width, height]")
        if abs(np.linalg.det(projection[:, [0, 1, 3]])) < 1e-15:
            raise UserError(f"{path}: projection is singular (the floor would not map)")
        intrinsics = data.get("intrinsics")
        try:
            intr = None if intrinsics is None else Intrinsics.model_validate(intrinsics)
        except ValueError as exc:
            raise UserError(f"{path}: intrinsics: {exc}") from None
        error = data.get("reprojection_error") or {}
        markers = data.get("markers") or {}
        return cls(
            camera_id=str(need("camera")),
            image_size=(size[0], size[1]),
            projection=projection,
            intrinsics=intr,
            method=str(data.get("method", "")),
            rms_px=float(error.get("rms_px", 0.0)),
            max_px=float(error.get("max_px", 0.0)),
            rms_mm=float(error.get("rms_mm", 0.0)),
            max_mm=float(error.get("max_mm", 0.0)),
            markers_used=list(markers.get("used", [])),
            outliers=list(markers.get("outliers", [])),
            not_seen=list(markers.get("not_seen", [])),
            source=dict(data.get("source") or {}),
        )


def _rows(m: np.ndarray) -> list[list[float]]:
    return [[float(f"{v:.12g}") for v in row] for row in m]


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, 2) points through a 3×3 homography."""
    points = np.atleast_2d(points)
    q = points @ h[:, :2].T + h[:, 2]
    return q[:, :2] / q[:, 2:]


# --- fitting --------------------------------------------------------------------------------


class CalibrationError(UserError):
    """The reference image does not determine the camera (too few markers, coplanar, …)."""


def fit_calibration(
    camera_id: str,
    image_size: tuple[int, int],
    detections: list[MarkerDetection],
    reference: list[ReferenceMarker],
    intrinsics: Intrinsics | None = None,
    inlier_px: float = 2.0,
    seed: int = 0,
) -> CameraCalibration:
    """P from detected reference markers (corners already undistorted if intrinsics are given)."""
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
        projection, inliers = _fit_dlt(ids, world, image, inlier_px, seed)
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
    return calibration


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
) -> tuple[np.ndarray, list[int]]:
    """LO-RANSAC over markers around the DLT, then LM on the inliers.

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
    inliers = best[2]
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


# --- from images ----------------------------------------------------------------------------


def calibrate_image(
    image: np.ndarray,
    reference: list[ReferenceMarker],
    vision: Vision,
    camera_id: str,
    intrinsics: Intrinsics | None = None,
    inlier_px: float = 2.0,
) -> CameraCalibration:
    """Detect the reference markers in one image and fit the camera (see module docstring)."""
    detections = MarkerDetector(vision, intrinsics).detect(image)
    height, width = image.shape[:2]
    return fit_calibration(
        camera_id, (width, height), detections, reference, intrinsics, inlier_px=inlier_px
    )


def calibrate_virtual(lab: Lab, seed: int = 0) -> dict[str, CameraCalibration]:
    """Calibrations of the lab's virtual cameras, fitted from their rendered reference images.

    What an emulated lab's vision node uses in place of calibration files: each mounted camera
    renders the reference layout of ``sim_backend.layout`` (markers on the floor and at the
    robots' marker height), and the camera is calibrated from that image exactly as a real one
    would be — never from the renderer's true projection. A camera with configured
    ``intrinsics`` (a lens) is undistorted with them and fitted by PnP, as ``nsblab calibrate``
    does.
    """
    from nsblab.sim_backend.cameras import VirtualCamera
    from nsblab.sim_backend.layout import reference_layout

    size = lab.robots[0].marker_size_m
    out = {}
    for camera in lab.cameras:
        if camera.mount is None:
            raise UserError(f"cameras[{camera.id}]: not a virtual camera (no mount) to calibrate")
        layout = reference_layout(lab, camera)
        virtual = VirtualCamera(camera, lab, seed=seed)
        image = virtual.render_reference(layout)
        reference = [ReferenceMarker(i, x, y, z, size) for i, x, y, z in layout]
        out[camera.id] = calibrate_image(image, reference, lab.vision, camera.id, camera.intrinsics)
    return out


# --- intrinsics from ChArUco images ---------------------------------------------------------


def intrinsics_from_charuco(
    images: list[np.ndarray],
    squares: tuple[int, int],
    square_m: float,
    marker_m: float,
    dictionary: str,
    min_corners: int = 6,
) -> tuple[Intrinsics, float]:
    """K and the lens distortion from views of a ChArUco board (``cv2.calibrateCamera``).

    ``squares`` = (columns, rows) of the chessboard; ``square_m`` and ``marker_m`` the sides of
    a square and of the ArUco marker inside it. Views with fewer than ``min_corners`` chessboard
    corners are skipped; at least three usable views are needed (ten or more from varied angles
    are better). Returns the intrinsics (k1 k2 p1 p2 k3) and the rms reprojection error (px).
    """
    if marker_m >= square_m:
        raise CalibrationError("ChArUco: the marker must be smaller than the square")
    board = cv2.aruco.CharucoBoard(squares, square_m, marker_m, aruco_dictionary(dictionary))
    detector = cv2.aruco.CharucoDetector(board)
    objects, points, size = [], [], None
    for image in images:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if size is not None and (gray.shape[1], gray.shape[0]) != size:
            raise CalibrationError("ChArUco: the images differ in size")
        size = (gray.shape[1], gray.shape[0])
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            continue
        obj, img = board.matchImagePoints(corners, ids)
        objects.append(obj)
        points.append(img)
    if len(objects) < 3:
        raise CalibrationError(
            f"ChArUco: only {len(objects)} of {len(images)} image(s) show the "
            f"{squares[0]}×{squares[1]} board well enough; need at least 3"
        )
    rms, k, dist, _, _ = cv2.calibrateCamera(objects, points, size, None, None)
    intrinsics = Intrinsics(
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        dist=[float(v) for v in dist.ravel()],
    )
    return intrinsics, float(rms)
