"""Reference markers: markers at known floor places, read from and written to REF files.

A REF file is a YAML list of ``{id, x, y, z}`` (m; z the marker face height), each with an
optional ``size`` (m) and ``direction`` (rad, the marker's "up" on the floor, see
``nsblab.camera_model``), or a mapping ``{marker_size_m: S, markers: [...]}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from nsblab.camera_model import marker_corners
from nsblab.errors import UserError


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
