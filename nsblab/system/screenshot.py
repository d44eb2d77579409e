"""Save an SVG screenshot of the monitor watching a live emulated mission (for the docs).

``python -m nsblab.system.screenshot docs/monitor.svg [--after 15]`` brings up the emulated
paper lab as processes, starts the mission, runs the real app headless for ``--after`` seconds
and saves what its screen shows.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path

from nsblab.monitor.app import MonitorApp
from nsblab.monitor.client import MonitorClient
from nsblab.system.lab import EmulatedLab

SIZE = (150, 32)  # columns, rows


async def _shoot(client: MonitorClient, out: Path, after_s: float) -> None:
    app = MonitorApp(client)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(after_s)
        app.save_screenshot(out.name, str(out.parent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the SVG file to write")
    parser.add_argument("--config", default="paper", help="lab file or built-in name")
    parser.add_argument("--after", type=float, default=15.0, help="seconds into the mission")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as run_dir, EmulatedLab(Path(run_dir), args.config) as lab:
        lab.mission("start")
        with MonitorClient(lab.lab) as client:
            asyncio.run(_shoot(client, out, args.after))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
