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
        f"Mission {c['mission']}, {c['robots']} robots, {c['projection']} projection, "
        f"{c['duration_s']:g} s; speeds in m/s; 'scaled' is the fraction of steps with "
        "ᾱ_k < 1; 'saturated steps' those where eq. (12) asked a wheel beyond its limit."
    )
    return "\n".join(lines)


# --- delays ---------------------------------------------------------------------------------

#: The goal of issue 12: at this delay, with prediction, entrapment and escort RMS errors stay
#: within these fractions of the zero-delay run.
GOAL_DELAY_S = 0.14
GOAL_ENTRAPMENT = 0.05
GOAL_ESCORT_RMS = 0.10

DelayRun = tuple[float, str, dict[str, Any]]  # delay (s), compensation, summary


def compare_delays(setup: SimSetup, delays: list[float], out_dir: Path) -> list[DelayRun]:
    """Run the scenario at each delay with ``none`` and ``predict`` (once at 0 s, where they are
    the same run); each run goes to ``out_dir/delay-<ms>-<compensation>/``, the table to
    ``out_dir/compare-delays.md``."""
    runs = []
    for delay in delays:
        for compensation in ("none",) if delay == 0 else ("none", "predict"):
            result = simulate(setup.with_delay(delay, compensation))
            label = f"delay-{delay * 1e3:.0f}ms" + (f"-{compensation}" if delay else "")
            write_run(result, out_dir / label)
            runs.append((delay, compensation, result.summary))
    (out_dir / "compare-delays.md").write_text(delay_table(runs) + "\n", encoding="utf-8")
    return runs


def _change(value: float | None, reference: float | None) -> float | None:
    """Relative change (value − reference)/reference, None where either is missing or 0."""
    if value is None or not reference:
        return None
    return (value - reference) / reference


def worst_escort_change(summary: dict[str, Any], reference: dict[str, Any]) -> float | None:
    """The largest relative change of a task's escort RMS error against the reference run (tasks
    whose reference error is 0, e.g. obstacle avoidance, are left out)."""
    mine, theirs = summary["escort_rms_errors"], reference["escort_rms_errors"]
    if mine is None or theirs is None:
        return None
    changes = [_change(mine[k], theirs[k]) for k in theirs]
    changes = [c for c in changes if c is not None]
    return max(changes) if changes else None


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1%}"


def delay_table(runs: list[DelayRun]) -> str:
    """A markdown table: one row per (delay, compensation), Δ against the 0 ms run; then the
    goal lines with ✓/✗."""
    reference = next((s for d, _, s in runs if d == 0), None)
    tasks = [k for k, v in ((reference or runs[0][2])["escort_rms_errors"] or {}).items() if v]
    head = ["delay (ms)", "compensation", "entrapment (s)", "Δ entrapment"]
    head += [f"escort RMS {k}" for k in tasks]
    head += ["worst Δ RMS", "sign changes /wheel/s", "max ‖v_P‖ (m/s)", "‖v_P‖ ≤ v_max"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for delay, compensation, s in runs:
        rms = s["escort_rms_errors"] or {}
        v_max = s["config"]["v_max_m_s"]
        cells = [
            f"{delay * 1e3:.0f}",
            compensation if delay else "-",
            _cell(s["entrapment_time_s"], 2),
            _percent(_change(s["entrapment_time_s"], reference and reference["entrapment_time_s"])),
        ]
        cells += [f"{rms[k]:.4f}" if k in rms else "-" for k in tasks]
        cells += [
            _percent(worst_escort_change(s, reference) if reference else None),
            f"{s['wheel_sign_changes_per_s']:.3f}",
            f"{s['max_robot_speed_m_s']:.4f}",
            "✓" if s["max_robot_speed_m_s"] <= v_max + 1e-9 else "✗",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    c = runs[0][2]["config"]
    lines += ["", *goal_lines(runs), ""]
    lines.append(
        f"Mission {c['mission']}, {c['robots']} robots, {c['method']}/{c['space']},"
        f" {c['duration_s']:g} s; Δ against the 0 ms run; escort RMS over the samples where the"
        " team escorts the target, of the true state; sign changes of each applied wheel speed"
        " with |w| ≥ 16 mm/s; v_max"
        f" {c['v_max_m_s']:g} m/s."
    )
    return "\n".join(lines)


def goal_lines(runs: list[DelayRun]) -> list[str]:
    """'140 ms predict: entrapment within 5 % … ✓' and the escort RMS line, if the runs have
    both the 0 ms and the 140 ms predict run."""
    reference = next((s for d, _, s in runs if d == 0), None)
    goal = next((s for d, c, s in runs if abs(d - GOAL_DELAY_S) < 1e-9 and c == "predict"), None)
    if reference is None or goal is None:
        return [f"(goal lines need the 0 and {GOAL_DELAY_S * 1e3:.0f} ms runs)"]
    entrapment = _change(goal["entrapment_time_s"], reference["entrapment_time_s"])
    escort = worst_escort_change(goal, reference)
    label = f"{GOAL_DELAY_S * 1e3:.0f} ms predict"
    return [
        f"- {label}: entrapment within {GOAL_ENTRAPMENT:.0%} of 0 ms:"
        f" {_mark(entrapment, GOAL_ENTRAPMENT)} ({_percent(entrapment)})",
        f"- {label}: escort RMS within {GOAL_ESCORT_RMS:.0%} of 0 ms:"
        f" {_mark(escort, GOAL_ESCORT_RMS)} (worst task {_percent(escort)})",
    ]


def _mark(change: float | None, limit: float) -> str:
    return "✓" if change is not None and abs(change) <= limit else "✗"
