"""How much accuracy a calibration bought, on poses not used to calibrate.

Virtual robot: a controller that believes the parameters p̂ commands a target
pose X by the joints q = IK(p̂, X); the true robot then goes to FK(p_true, q).
The position error is |FK(p_true, IK(p̂, X)) − X| over the coordinates in mm,
for p̂ = nominal (before) and p̂ = calibrated (after).

Real robot: held-out measurements (q, X_measured); the error is the distance
between the pose predicted from the joints, FK(p̂, q), and the measured one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pmcalib.errors import InputError
from pmcalib.kinematics import forward_kinematics, inverse_kinematics
from pmcalib.robot import Robot
from pmcalib.selection import Selection, grid, usable, usable_sequence


@dataclass(frozen=True)
class ErrorStats:
    """Position error statistics in mm."""

    rms: float
    p95: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: npt.NDArray[np.float64]) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        return cls(float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 95)),
                   float(np.max(e)), len(e))

    def as_dict(self) -> dict[str, float | int]:
        return {"rms": self.rms, "p95": self.p95, "max": self.max, "n": self.n}


@dataclass(frozen=True)
class Validation:
    """Errors before (nominal) and after (calibrated) at the validation poses."""

    method: str
    poses: npt.NDArray[np.float64]
    before: npt.NDArray[np.float64]
    after: npt.NDArray[np.float64]

    @property
    def before_stats(self) -> ErrorStats:
        return ErrorStats.of(self.before)

    @property
    def after_stats(self) -> ErrorStats:
        return ErrorStats.of(self.after)

    @property
    def improvement(self) -> float:
        return self.before_stats.rms / max(self.after_stats.rms, 1e-300)

    def as_dict(self) -> dict:
        return {"method": self.method, "before": self.before_stats.as_dict(),
                "after": self.after_stats.as_dict(), "improvement": self.improvement,
                "unit": "mm"}


def _length_columns(robot: Robot) -> npt.NDArray[np.bool_]:
    mech = robot.mechanism
    return mech.length_mask(mech.pose)


def validation_poses(robot: Robot, selection: float | Selection) -> npt.NDArray[np.float64]:
    """Usable poses none of which is a calibration pose: those of the grid offset by
    half a step (``selection``: the grid step, or a Selection from a grid), or, for a
    quasi-random Selection, the next 2·len(selection) usable points of the sequence."""
    if isinstance(selection, Selection) and selection.step is None:
        start = selection.sequence_end or 0
        x, _, _, _ = usable_sequence(robot, start, 2 * len(selection), selection.min_margin)
        if len(x) == 0:
            raise InputError("no usable validation pose in the quasi-random sequence")
        return x
    step = selection.step if isinstance(selection, Selection) else float(selection)
    x, _, _ = usable(robot, grid(robot, step, offset=step / 2))
    if len(x) == 0:
        raise InputError("no usable validation pose on the half-step offset grid")
    return x


def validate_virtual(robot: Robot, calibrated: npt.ArrayLike,
                     poses: npt.ArrayLike) -> Validation:
    """Errors of nominal and calibrated parameters against the true robot."""
    if robot.true is None:
        raise InputError(f"{robot.source}: not a virtual robot (no [true] section); validate "
                         "against held-out measurements instead")
    x = np.asarray(poses, dtype=np.float64)
    mm = _length_columns(robot)

    def error(p):
        q = inverse_kinematics(robot, p, x)
        reached = forward_kinematics(robot, robot.true, q)
        return np.linalg.norm((reached - x)[:, mm], axis=1)

    before, after = error(robot.nominal), error(np.asarray(calibrated, dtype=np.float64))
    ok = np.isfinite(before) & np.isfinite(after)
    if not ok.any():
        raise InputError("no validation pose is reachable by the true robot")
    return Validation("virtual: |FK(true, IK(p, X)) - X|", x[ok], before[ok], after[ok])


def validate_measured(robot: Robot, calibrated: npt.ArrayLike, joints: npt.ArrayLike,
                      poses: npt.ArrayLike) -> Validation:
    """Errors of the poses predicted from held-out joint readings against the measured ones."""
    q = np.asarray(joints, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    mm = _length_columns(robot)

    def error(p):
        predicted = forward_kinematics(robot, p, q)
        return np.linalg.norm((predicted - x)[:, mm], axis=1)

    before, after = error(robot.nominal), error(np.asarray(calibrated, dtype=np.float64))
    ok = np.isfinite(before) & np.isfinite(after)
    if not ok.any():
        raise InputError("no held-out measurement can be predicted by forward kinematics")
    return Validation("measured: |FK(p, q) - X_measured|", x[ok], before[ok], after[ok])


def noise_floor(robot: Robot, doc: dict) -> tuple[float, str] | None:
    """RMS position error that the measurement noise alone gives on held-out poses:
    √(Σ σ_i²) over the pose coordinates in mm, with σ as the calibration was told it
    (result ``pose_std``) or estimated it (``sigma``, mm per coordinate); None if the
    result says neither."""
    mech = robot.mechanism
    mm = [n for n, length in zip(mech.pose, mech.length_mask(mech.pose), strict=True) if length]
    given = doc.get("pose_std")
    if isinstance(given, dict) and all(isinstance(given.get(n), (int, float)) for n in mm):
        return (math.sqrt(sum(float(given[n]) ** 2 for n in mm)),
                "the pose noise the calibration was given")
    sigma = doc.get("sigma")
    if not doc.get("sigma_given") and isinstance(sigma, (int, float)) and sigma > 0:
        return (float(sigma) * math.sqrt(len(mm)),
                f"σ = {sigma:.3g} mm per coordinate, estimated by the calibration")
    return None


def noise_floor_spread(robot: Robot, rms: float, n: int) -> float:
    """How much the RMS error at ``n`` held-out poses scatters from noise alone, one
    standard deviation: with k length coordinates of Gaussian noise the squared error of
    a pose is σ²·χ²_k, so its mean over n poses has a relative spread √(2/(k·n)) and
    the RMS half that (rms / √(2·k·n))."""
    k = max(1, int(robot.mechanism.length_mask(robot.mechanism.pose).sum()))
    return float(rms / math.sqrt(2 * k * max(n, 1)))


def noise_floor_text(robot: Robot, floor: tuple[float, str], n: int) -> str:
    """The sentence that says what the noise floor is: the error expected from the noise
    of the held-out measurements alone, with its spread; not a bound."""
    rms, how = floor
    spread = noise_floor_spread(robot, rms, n)
    return (f"the measurement noise alone is expected to give an RMS of {rms:.4f} ± "
            f"{spread:.4f} mm at these {n} poses ({how}): what a perfect calibration would "
            "show against noisy measurements, an expectation with that spread, not a bound "
            "(a calibrated RMS a little below it is chance); what is well above it is "
            "model error and the calibration's own uncertainty")
