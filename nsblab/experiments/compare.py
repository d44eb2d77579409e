"""``nsblab sim --compare``: the scenario with every saturation method, side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nsblab.experiments.offline import SimSetup, simulate, write_run

#: The runs of ``--compare``: every method, in both spaces where the space changes anything
#: (``none`` ignores it: the raw sum is sent and the wheels clamp; ``sequential_norm`` is the
#: Euclidean bound on ‖v_P‖, an operational-space rule).
COMPARE_RUNS: tuple[tuple[str, str], ...] = (
    ("none", "operational"),
    ("uniform", "operational"),
    ("uniform", "actuator"),
    ("worst_case", "operational"),
    ("worst_case", "actuator"),
    ("sequential", "operational"),
    ("sequential", "actuator"),
    ("sequential_norm", "operational"),
)


def run_label(method: str, space: str) -> str:
    """``sequential/actuator``; ``none`` alone, since it ignores the space."""
    return "none" if method == "none" else f"{method}/{space}"


def compare(setup: SimSetup, out_dir: Path) -> list[tuple[str, dict[str, Any]]]:
    """Run the scenario with every method of ``COMPARE_RUNS``; each run's summary and trace go
    to ``out_dir/<method>-<space>/``, the table to ``out_dir/compare.md``."""
    runs = []
    for method, space in COMPARE_RUNS:
        result = simulate(setup.with_saturation(method, space))
        write_run(result, out_dir / run_label(method, space).replace("/", "-"))
        runs.append((run_label(method, space), result.summary))
    (out_dir / "compare.md").write_text(compare_table(runs) + "\n", encoding="utf-8")
    return runs


def _cell(value: float | None, digits: int = 3, missing: str = "never") -> str:
    return missing if value is None else f"{value:.{digits}f}"


def clamp_note(config: dict[str, Any]) -> str:
    """The line saying which limit the world clamps wheels to, and which the controller keeps."""
    return (
        "world clamps wheels to the robot's physical limit"
        f" ±{config['wheel_speed_physical_max_m_s']:.3f} m/s ({config['physical_max_units']}"
        f" units); controller limit ±{config['wheel_speed_max_m_s']:g} m/s"
    )


def compare_table(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """A markdown table: one row per run; times (s), speeds (m/s), RMS errors, scaled fractions."""
    tasks = list(runs[0][1]["rms_errors"])
    head = [
        "method",
        "entrapment (s)",
        "target arrived (s)",
        "done (s)",
        "max ‖v_d‖ cmd",
        "max ‖v_P‖ world",
        "max wheel",
        "saturated steps",
        "min robot dist (m)",
    ]
    head += [f"RMS {k}" for k in tasks] + [f"scaled {k}" for k in tasks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, s in runs:
        cells = [
            label,
            _cell(s["entrapment_time_s"], 2),
            _cell(s["destination_reached_time_s"], 2),
            _cell(s["done_time_s"], 2),
            _cell(s["max_command_speed_m_s"]),
            _cell(s["max_robot_speed_m_s"]),
            _cell(s["max_wheel_speed_m_s"]),
            f"{s['saturated_fraction']:.0%}",
            _cell(s["min_robot_distance_m"], missing="-"),
        ]
        cells += [f"{s['rms_errors'][k]:.4f}" for k in tasks]
        cells += [f"{s['scaled_fraction'][k]:.0%}" for k in tasks]
        lines.append("| " + " | ".join(cells) + " |")
    c = runs[0][1]["config"]
    lines.append("")
    lines.append(
        f"The {clamp_note(c)}, v_max {c['v_max_m_s']:g} m/s. 'none' is unmanaged: only the"
        " physical limit holds its wheels (on a live robot the driver also clamps it to the"
        " controller limit)."
    )
    lines.append("")
    lines.append(
        f"Scenario {c['scenario']}, {c['robots']} robots, {c['projection']} projection, "
        f"{c['duration_s']:g} s; speeds in m/s; 'scaled' is the fraction of steps with "
        "ᾱ_k < 1; 'saturated steps' those where eq. (12) asked a wheel beyond its limit."
    )
    return "\n".join(lines)
