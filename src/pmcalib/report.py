"""Text outputs of a run: the terminal tables, result.json's content and report.md."""

from __future__ import annotations

import math

import numpy as np

from pmcalib.calibration import CalibrationResult
from pmcalib.robot import Robot
from pmcalib.validation import Validation


def fmt(robot: Robot, name: str, value: float) -> str:
    """A parameter value in its unit's natural precision."""
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.6f}" if robot.mechanism.units[name] == "rad" else f"{value:.4f}"


def fmt_change(robot: Robot, name: str, value: float) -> str:
    if robot.mechanism.units[name] == "rad":
        return f"{value:+.6f}"
    return f"{value:+.4f}"


def parameter_rows(robot: Robot, result: CalibrationResult,
                   std_errors: dict[str, float] | None = None) -> list[list[str]]:
    mech = robot.mechanism
    rows = []
    for i, name in enumerate(mech.params):
        row = [name, mech.units[name], fmt(robot, name, result.initial[i]),
               fmt(robot, name, result.values[i]),
               fmt_change(robot, name, result.values[i] - result.initial[i])]
        if std_errors is not None:
            row.append(f"{std_errors.get(name, float('nan')):.2g}")
        if robot.true is not None:
            row += [fmt(robot, name, robot.true[i]),
                    f"{result.values[i] - robot.true[i]:+.2e}"]
        rows.append(row)
    return rows


def parameter_header(robot: Robot, with_std: bool) -> list[str]:
    head = ["parameter", "unit", "nominal", "calibrated", "change"]
    if with_std:
        head.append("std. error")
    if robot.true is not None:
        head += ["true", "error"]
    return head


def text_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) if i > 1 else h.ljust(w) for i, (h, w) in
                     enumerate(zip(header, widths, strict=True)))
    out = [line, "-" * len(line)]
    for r in rows:
        out.append("  ".join(c.rjust(w) if i > 1 else c.ljust(w) for i, (c, w) in
                             enumerate(zip(r, widths, strict=True))))
    return "\n".join(out)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |",
           "|" + "|".join("---" if i < 2 else "---:" for i in range(len(header))) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def convergence_rows(result: CalibrationResult) -> list[list[str]]:
    rows = [[str(it.iteration), f"{it.residual_norm:.4e}", f"{it.step_norm:.4e}"]
            for it in result.history]
    rows.append(["final", f"{result.residual_norm:.4e}", ""])
    return rows


CONVERGENCE_HEADER = ["iteration k", "‖f(d_k)‖", "‖Δd_k‖"]


def validation_rows(validation: Validation) -> list[list[str]]:
    b, a = validation.before_stats, validation.after_stats
    return [["RMS", f"{b.rms:.4f}", f"{a.rms:.4f}"],
            ["95th percentile", f"{b.p95:.4f}", f"{a.p95:.4f}"],
            ["max", f"{b.max:.4f}", f"{a.max:.4f}"]]


VALIDATION_HEADER = ["position error [mm]", "nominal", "calibrated"]


def report_markdown(robot: Robot, result: CalibrationResult, *, std_errors: dict | None,
                    selection: dict, measurement: dict, validation: Validation | None,
                    figures: dict[str, str]) -> str:
    """report.md: the outcome of a run, readable on its own."""
    mech = robot.mechanism
    lines = [f"# Calibration report: {robot.name}", ""]
    verdict = "converged" if result.converged else "did NOT converge"
    lines.append(
        f"Mechanism **{mech.name}** ({mech.title}), robot file `{robot.source}`. "
        f"Gauss-Newton from the nominal parameters {verdict} after {result.iterations} "
        f"iterations ({result.stop_reason}), using {result.n_poses} measured poses.")
    if validation is not None:
        b, a = validation.before_stats, validation.after_stats
        lines.append("")
        lines.append(
            f"**Outcome:** at {b.n} validation poses not used for calibration, the RMS "
            f"position error fell from **{b.rms:.3f} mm** with the nominal parameters to "
            f"**{a.rms:.4f} mm** after calibration ({validation.improvement:.0f}× smaller; "
            f"worst case {b.max:.3f} → {a.max:.4f} mm).")
    lines += ["", "## Parameters", ""]
    lines.append(markdown_table(parameter_header(robot, std_errors is not None),
                                parameter_rows(robot, result, std_errors)))
    lines.append("")
    lines.append("Lengths in mm, angles in radians. *change* = calibrated − nominal"
                 + ("; *error* = calibrated − true (known only for a virtual robot)."
                    if robot.true is not None else "."))
    if std_errors is not None:
        lines.append("*std. error*: one standard deviation of the estimate, from the "
                     "residuals and the identification Jacobian at the solution.")
    lines += ["", "## Calibration points", ""]
    lines.append(selection["text"])
    lines.append("")
    lines.append(measurement["text"])
    if "points" in figures:
        lines += ["", f"![calibration points]({figures['points']})"]
    lines += ["", "## Convergence", ""]
    lines.append(markdown_table(CONVERGENCE_HEADER, convergence_rows(result)))
    lines.append("")
    lines.append("‖f‖ is the Euclidean norm of the stacked loop-closure residuals "
                 "(mm²), ‖Δd‖ that of the parameter update (mixed units).")
    if "convergence" in figures:
        lines += ["", f"![convergence]({figures['convergence']})"]
    if validation is not None:
        lines += ["", "## Validation", ""]
        lines.append(f"Method: {validation.method}, at {validation.before_stats.n} poses of "
                     "the workspace grid offset by half a step.")
        lines.append("")
        lines.append(markdown_table(VALIDATION_HEADER, validation_rows(validation)))
        if "error_map" in figures:
            lines += ["", f"![position error map]({figures['error_map']})"]
    lines += ["", "## Files", "",
              "- `points.csv`: the selected calibration poses (joints from the analytic "
              "inverse kinematics at the nominal parameters, and the grid pose)",
              "- `measurements.csv`: joint readings and measured poses used to calibrate",
              "- `result.json`: calibrated parameters, standard errors, iterations, "
              "validation", ""]
    return "\n".join(lines)


def std_errors_from_jacobian(jac: np.ndarray, residual: np.ndarray,
                             names: tuple[str, ...]) -> dict[str, float]:
    """Standard errors s·sqrt(diag((JᵀJ)⁻¹)), s² = ‖r‖²/(M − P), through the SVD."""
    m, p = jac.shape
    scale = np.linalg.norm(jac, axis=0)
    _, s, vt = np.linalg.svd(jac / scale, full_matrices=False)
    sigma2 = float(residual @ residual) / max(m - p, 1)
    cov_scaled = (vt.T / s**2) @ vt
    se = np.sqrt(sigma2 * np.diag(cov_scaled)) / scale
    return dict(zip(names, map(float, se), strict=True))
