"""The thin Gauss-Newton runner on the loop-closure residuals.

    d_{k+1} = d_k + Δd_k,   Δd_k = argmin ‖J(d_k) Δd + f(d_k)‖

with f the generated constraints of every pose stacked into one vector and J
their generated parameter Jacobian.  Nothing here knows any mechanism.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from pmcalib.errors import DivergedError, InputError
from pmcalib.linalg import least_squares_step
from pmcalib.mechanisms import Mechanism, mechanism
from pmcalib.solver import gauss_newton  # issue 5

#: issue 5: calibrate() runs pmcalib.solver.gauss_newton (same rule, same numbers);
#: False runs the reference loop below (the tests compare the two).
FAST_SOLVER = True

#: Stop when ‖Δd‖ <= STEP_TOLERANCE · (STEP_TOLERANCE + ‖d‖).
STEP_TOLERANCE = 1e-8
MAX_ITERATIONS = 20


@dataclass(frozen=True)
class Iteration:
    """One Gauss-Newton step: the residual norm ‖f(d_k)‖ before it and ‖Δd_k‖."""

    iteration: int
    residual_norm: float
    step_norm: float

    def as_dict(self) -> dict[str, float | int]:
        return {"iteration": self.iteration, "residual_norm": self.residual_norm,
                "step_norm": self.step_norm}


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated parameters, the per-iteration history and why the solve stopped."""

    mechanism: Mechanism
    initial: npt.NDArray[np.float64]
    values: npt.NDArray[np.float64]
    history: tuple[Iteration, ...]
    converged: bool
    stop_reason: str
    residual_norm: float
    n_poses: int
    singular_values: npt.NDArray[np.float64] = field(repr=False)

    @property
    def parameters(self) -> dict[str, float]:
        """Calibrated values by name, in PARAMS order."""
        return dict(zip(self.mechanism.params, map(float, self.values), strict=True))

    @property
    def initial_parameters(self) -> dict[str, float]:
        return dict(zip(self.mechanism.params, map(float, self.initial), strict=True))

    @property
    def iterations(self) -> int:
        return len(self.history)

    @property
    def residual_rms(self) -> float:
        m = self.n_poses * len(self.mechanism.constraint_names)
        return float(self.residual_norm / np.sqrt(m))

    def as_dict(self) -> dict:
        return {
            "mechanism": self.mechanism.name,
            "parameters": self.parameters,
            "initial": self.initial_parameters,
            "converged": self.converged,
            "stop_reason": self.stop_reason,
            "iterations": [it.as_dict() for it in self.history],
            "n_poses": self.n_poses,
            "residual_norm": self.residual_norm,
            "residual_rms": self.residual_rms,
            "units": {n: self.mechanism.units[n] for n in self.mechanism.params},
        }


def parameter_vector(mech: Mechanism, values: Mapping[str, float] | npt.ArrayLike,
                     what: str = "initial") -> npt.NDArray[np.float64]:
    """Parameters in PARAMS order from an array or a mapping by name."""
    if isinstance(values, Mapping):
        for name in values:
            if name not in mech.params:
                raise InputError(f"{what}: mechanism {mech.name} has no parameter {name!r} "
                                 f"(parameters: {', '.join(mech.params)})")
        missing = [n for n in mech.params if n not in values]
        if missing:
            raise InputError(f"{what}: missing parameter(s) {', '.join(missing)}")
        vec = np.array([float(values[n]) for n in mech.params])
    else:
        vec = np.asarray(values, dtype=np.float64)
        if vec.shape != (len(mech.params),):
            raise InputError(f"{what}: expected {len(mech.params)} values in the order "
                             f"{', '.join(mech.params)}; got shape {vec.shape}")
    bad = [n for n, v in zip(mech.params, vec, strict=True) if not np.isfinite(v)]
    if bad:
        raise InputError(f"{what}: parameter(s) {', '.join(bad)} not finite")
    return vec


def check_rows(mech: Mechanism, joints: npt.ArrayLike, poses: npt.ArrayLike,
               ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Joint and pose arrays of matching length, finite, with enough rows."""
    q = np.asarray(joints, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    for arr, names, label in ((q, mech.joints, "joints"), (x, mech.pose, "poses")):
        if arr.ndim != 2 or arr.shape[1] != len(names):
            raise InputError(f"{label} must be (N, {len(names)}) with columns "
                             f"{', '.join(names)}; got shape {arr.shape}")
        finite = np.isfinite(arr)
        if not finite.all():
            row, col = map(int, np.argwhere(~finite)[0])
            raise InputError(f"{label} row {row}, column {names[col]}: value "
                             f"{arr[row, col]} is not finite")
    if len(q) != len(x):
        raise InputError(f"{len(q)} joint rows but {len(x)} pose rows")
    if len(q) < mech.min_poses:
        raise InputError(f"{len(q)} poses are too few to calibrate {len(mech.params)} "
                         f"parameters of {mech.name}: need at least {mech.min_poses}")
    return q, x


def calibrate(
    mech: str | Mechanism,
    initial: Mapping[str, float] | npt.ArrayLike,
    joints: npt.ArrayLike,
    poses: npt.ArrayLike,
    *,
    max_iterations: int = MAX_ITERATIONS,
    step_tolerance: float = STEP_TOLERANCE,
) -> CalibrationResult:
    """Gauss-Newton from ``initial`` on the loop-closure residuals of every pose.

    Parameters
    ----------
    mech : mechanism name or object
    initial : starting values, array in PARAMS order or mapping by name
    joints : (N, len(JOINTS)) joint readings
    poses : (N, len(POSE)) measured poses

    Raises
    ------
    InputError : malformed input
    RankDeficientError : the data cannot tell some parameters apart (names them)
    DivergedError : a step made the residual grow or gave non-finite values
    """
    m = mechanism(mech)
    d = parameter_vector(m, initial)
    q, x = check_rows(m, joints, poses)
    if max_iterations < 1:
        raise InputError(f"max_iterations must be at least 1, got {max_iterations}")
    # --- issue 5: the fast path (normal equations in chunks of poses) ---------------
    if FAST_SOLVER:
        sol = gauss_newton(m, d, q, x, max_iterations=max_iterations,
                           step_tolerance=step_tolerance)
        return CalibrationResult(m, d, sol.values, tuple(
            Iteration(k, a, b) for k, (a, b) in enumerate(sol.history)), sol.converged,
            sol.stop_reason, sol.residual_norm, len(q), sol.singular_values)
    # --- end issue 5 ----------------------------------------------------------------
    names = m.params
    f, jac = m.linearize(d, q, x)
    r = f.reshape(-1)
    norm = float(np.linalg.norm(r))
    history: list[Iteration] = []
    converged = False
    reason = f"reached the maximum of {max_iterations} iterations"
    singular = np.array([])
    for k in range(max_iterations):
        step = least_squares_step(jac.reshape(len(r), -1), r, names)
        singular = step.singular_values
        d_new = d + step.delta
        f_new, jac_new = m.linearize(d_new, q, x)
        r_new = f_new.reshape(-1)
        norm_new = float(np.linalg.norm(r_new))
        step_norm = float(np.linalg.norm(step.delta))
        history.append(Iteration(k, norm, step_norm))
        if not np.isfinite(norm_new) or not np.isfinite(d_new).all():
            raise DivergedError(f"iteration {k}: the step gave non-finite residuals; start "
                                "from values closer to the robot's geometry")
        small = step_norm <= step_tolerance * (step_tolerance + float(np.linalg.norm(d)))
        if norm_new > norm * (1 + 1e-9) + 1e-12 and not small:
            raise DivergedError(
                f"iteration {k}: the residual grew from {norm:.6g} to {norm_new:.6g}; the "
                "initial values may be too far from the robot's geometry, or the "
                "measurements do not fit this mechanism and its modes"
            )
        d, r, jac, norm = d_new, r_new, jac_new, norm_new
        if small:
            converged = True
            reason = f"step below tolerance ({step_norm:.2g} <= {step_tolerance:g}·‖d‖)"
            break
    return CalibrationResult(m, parameter_vector(m, initial), d, tuple(history), converged,
                             reason, norm, len(q), singular)
