"""The seed's experiment: select points, measure, calibrate, validate, draw, report."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pmcalib import figures, io, report
from pmcalib.calibration import CalibrationResult, calibrate
from pmcalib.robot import Robot
from pmcalib.selection import (
    DEFAULT_BUDGET,
    DEFAULT_MARGIN,
    Selection,
    grid,
    select_uniform,
    usable,
)
from pmcalib.simulation import Measurements, simulate
from pmcalib.validation import Validation, validate_virtual, validation_poses


def points_csv(robot: Robot, sel: Selection) -> str:
    mech = robot.mechanism
    comments = [f"calibration points for {robot.name} ({mech.name})",
                f"workspace grid step {sel.step:g} mm, {len(sel)} usable of {sel.grid_size} "
                f"grid poses, singularity margin > {sel.min_margin:g}",
                "joints from the analytic inverse kinematics at the nominal parameters"]
    return io.format_csv(mech.joints + mech.pose, np.hstack([sel.joints, sel.poses]),
                         comments)


def measurements_csv(robot: Robot, meas: Measurements, note: str) -> str:
    mech = robot.mechanism
    return io.format_csv(mech.joints + mech.pose, np.hstack([meas.joints, meas.poses]),
                         [f"measurements of {robot.name} ({mech.name})", note])


def selection_text(sel: Selection) -> str:
    chosen = ("chosen so that the number of usable poses is the largest not over the "
              f"budget of {sel.budget}") if sel.budget is not None else "given"
    return (f"A uniform grid over the workspace with step **{sel.step:g} mm** ({chosen}) "
            f"has {sel.grid_size} poses; {len(sel)} of them are usable: the analytic "
            "inverse kinematics in the robot's working modes exists, the joints are within "
            "their limits, the forward kinematics in its assembly mode gives the pose back, "
            f"and the singularity margin exceeds {sel.min_margin:g}.")


@dataclass
class RunOutcome:
    robot: Robot
    selection: Selection
    measurements: Measurements
    result: CalibrationResult
    validation: Validation | None
    std_errors: dict[str, float]
    files: list = field(default_factory=list)


def result_document(robot: Robot, result: CalibrationResult, std_errors: dict[str, float],
                    **extra) -> dict:
    """result.json: DESIGN.md's fields plus what helps."""
    doc = result.as_dict()
    doc.setdefault("std_errors", std_errors)
    doc["robot"] = {"name": robot.name, "source": robot.source}
    if robot.true is not None:
        doc["true"] = robot.by_name(robot.true)
        doc["errors"] = robot.by_name(result.values - robot.true)
    doc.update(extra)
    return doc


def final_std_errors(result: CalibrationResult) -> dict[str, float]:
    """The result's standard errors by parameter name."""
    return dict(zip(result.mechanism.params, map(float, result.std_errors), strict=True))


def run(robot: Robot, out: str, *, budget: int | None = DEFAULT_BUDGET,
        step: float | None = None, margin: float = DEFAULT_MARGIN, seed: int = 0,
        noise_std: float | None = None, max_iterations: int = 20,
        formulation: str | None = None, loss: str = "linear", fix=None,
        log=print) -> RunOutcome:
    """The whole experiment on a virtual robot; writes everything into ``out`` at the end."""
    folder = io.OutputFolder(out)
    sel = select_uniform(robot, budget=budget, step=step, min_margin=margin)
    log(f"selected {len(sel)} calibration poses (grid step {sel.step:g} mm, "
        f"{sel.grid_size} grid poses)")
    meas = simulate(robot, sel.joints, noise_std=noise_std, seed=seed)
    sigma = robot.noise_std if noise_std is None else noise_std
    note = f"simulated on the [true] parameters, noise σ = {sigma:g} mm, seed {seed}"
    if len(meas.dropped):
        log(meas.dropped_message("calibration pose"))
        note += "; " + meas.dropped_message("calibration pose")
    options = {} if formulation is None else {"formulation": formulation}
    result = calibrate(robot.mechanism, robot.nominal, meas.joints, meas.poses,
                       max_iterations=max_iterations, loss=loss, fix=fix,
                       assembly=robot.assembly_arg, **options)
    std = final_std_errors(result)
    val = validate_virtual(robot, result.values, validation_poses(robot, sel.step))

    norms = [it.residual_norm for it in result.history] + [result.residual_norm]
    steps = [it.step_norm for it in result.history]
    pngs = {"points": "fig1_points.png", "convergence": "fig2_convergence.png",
            "error_map": "fig3_error_map.png", "position_std": "fig4_position_std.png"}
    region, _, _ = usable(robot, grid(robot, sel.step / 3), margin)
    folder.add(pngs["points"], figures.points_figure(robot, sel.joints, sel.poses, sel.step,
                                                     region))
    folder.add(pngs["convergence"], figures.convergence_figure(norms, steps))
    folder.add(pngs["error_map"], figures.error_map_figure(robot, val.poses, val.before,
                                                           val.after))
    if len(robot.mechanism.pose) == 2:  # a map over a planar workspace
        from pmcalib.design import figure_position_map

        folder.add(pngs["position_std"], figure_position_map(robot, result.covariance,
                                                             poses=meas.poses))
    else:
        del pngs["position_std"]
    folder.add("points.csv", points_csv(robot, sel))
    folder.add("measurements.csv", measurements_csv(robot, meas, note))
    doc = result_document(
        robot, result, std,
        selection={"strategy": "uniform", "step": sel.step, "n_points": len(sel),
                   "grid_size": sel.grid_size, "budget": sel.budget, "margin": margin},
        measurement={"noise_std": sigma, "seed": seed,
                     "dropped_rows": [int(i) for i in meas.dropped]},
        validation=val.as_dict(),
    )
    folder.add("result.json", io.format_json(doc))
    measurement_text = (f"Measured on the virtual robot's true parameters with noise "
                        f"σ = {sigma:g} mm (seed {seed}): {len(meas)} poses"
                        + (f"; {meas.dropped_message('calibration pose')}."
                           if len(meas.dropped) else "; all reachable."))
    folder.add("report.md", report.report_markdown(
        robot, result, std_errors=std, selection={"text": selection_text(sel)},
        measurement={"text": measurement_text}, validation=val, figures=pngs,
        uncertainty=report.uncertainty_markdown(robot, result)))
    files = folder.commit()
    return RunOutcome(robot, sel, meas, result, val, std, files)
