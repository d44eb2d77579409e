"""``nsblab render``: write what each virtual camera sees as PNG, so a person can look at it.

``nsblab render --config FILE --out DIR`` renders the world at its start poses (robots at their
configured starts, the target at the mission start) as ``DIR/<camera>.png`` for every camera
with a mount. With ``--reference`` it also writes, per camera, a calibration image of reference
markers on the bare floor (``<camera>-reference.png``) and the matching REF file
(``<camera>-reference.yaml``: a list of ``{id, x, y, z}`` in metres, z the marker face height)
for ``nsblab calibrate``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import yaml

from nsblab.config.loader import load_config
from nsblab.errors import UserError
from nsblab.sim_backend.cameras import VirtualCamera
from nsblab.sim_backend.layout import reference_layout
from nsblab.sim_backend.world import World


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render",
        help="write each virtual camera's view of the world as PNG",
        description=__doc__.split("\n\n")[1],
    )
    parser.add_argument("--config", default="paper", help="lab file or built-in name (paper)")
    parser.add_argument("--out", required=True, type=Path, help="folder for the PNG files")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    parser.add_argument(
        "--reference",
        action="store_true",
        help="also write a reference-marker calibration image and REF file per camera",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    lab = load_config(args.config)
    cameras = [c for c in lab.cameras if c.mount is not None]
    if not cameras:
        raise UserError(f"{args.config}: cameras: no camera has a mount, nothing to render")
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from exc
    world = World(lab)
    for camera in cameras:
        virtual = VirtualCamera(camera, lab, seed=args.seed)
        _write_png(out / f"{camera.id}.png", virtual.render(world))
        if args.reference:
            layout = reference_layout(lab, camera)
            _write_png(out / f"{camera.id}-reference.png", virtual.render_reference(layout))
            _write_reference(out / f"{camera.id}-reference.yaml", layout)
    return 0


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise UserError(f"{path}: cannot write the image")
    print(path)


def _write_reference(path: Path, layout: list[tuple[int, float, float, float]]) -> None:
    """The REF file: one ``{id, x, y, z}`` per reference marker, metres."""
    rows = [
        {"id": marker_id, "x": round(x, 6), "y": round(y, 6), "z": round(z, 6)}
        for marker_id, x, y, z in layout
    ]
    header = "# Reference markers (id, floor x, y and face height z in metres), up along +y.\n"
    try:
        path.write_text(header + yaml.safe_dump(rows, sort_keys=False), encoding="utf-8")
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    print(path)
