"""The paper's escort as a mission file: python examples/escort/run.py [WHERE]

WHERE is offline (default, what ``nsblab sim`` runs), emulated or lab. With ``--figures`` the
paper's figures are written to runs/escort-<where>/.
"""

import sys
from pathlib import Path

import nsblab

HERE = Path(__file__).parent


def main(
    where: str = "offline", out: Path | None = None, figures: bool = False
) -> nsblab.RunResult:
    return nsblab.Experiment("paper").run(
        HERE / "mission.yaml", where=where, out=out, figures=figures
    )


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--figures"]
    where = args[0] if args else "offline"
    figures = "--figures" in sys.argv
    result = main(where, Path(f"runs/escort-{where}") if figures else None, figures)
    print(result.summary["phases"])
