"""Rendezvous with an obstacle in the way: python examples/rendezvous_obstacle/run.py [WHERE]

WHERE is offline (default), emulated or lab; the same mission runs in each.
"""

import sys
from pathlib import Path

import yaml

import nsblab

HERE = Path(__file__).parent


def main(where: str = "offline", out: Path | None = None) -> nsblab.RunResult:
    overrides = yaml.safe_load((HERE / "overrides.yaml").read_text())
    experiment = nsblab.Experiment("paper", overrides=overrides)
    return experiment.run(HERE / "mission.yaml", where=where, out=out, stop_when_done=1.0)


if __name__ == "__main__":
    result = main(*sys.argv[1:])
    print(result.summary["phases"])
