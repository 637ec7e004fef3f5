"""Choosing calibration poses: the seed's workspace grid and analytic inverse kinematics."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from pmcalib.errors import InputError
from pmcalib.kinematics import forward_kinematics, inverse_kinematics
from pmcalib.robot import Robot


def grid(robot: Robot, step: float, offset: float = 0.0) -> npt.NDArray[np.float64]:
    """Cartesian product of ``lo + offset : step : hi`` over every pose coordinate."""
    if not step > 0:
        raise InputError(f"grid step must be positive, got {step}")
    axes = []
    for lo, hi in robot.workspace:
        n = int(np.floor((hi - lo - offset) / step + 1e-9)) + 1
        axes.append(lo + offset + step * np.arange(max(n, 0)))
    return np.array(list(itertools.product(*axes)), dtype=np.float64).reshape(-1, len(axes))


def reachable(robot: Robot, poses: npt.ArrayLike, params: npt.ArrayLike | None = None,
              ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Joints by IK in the robot's working modes, and which poses are usable.

    A pose is usable when its IK exists, the joints are within the joint limits
    and the forward kinematics in the robot's assembly mode gives the pose back.
    """
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    q = inverse_kinematics(robot, p, x)
    ok = np.isfinite(q).all(axis=1)
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    with np.errstate(invalid="ignore"):
        ok &= ((q >= lo) & (q <= hi)).all(axis=1)
        x_fk = forward_kinematics(robot, p, q)
        scale = 1e-6 * (1.0 + np.abs(x).max(initial=1.0))
        ok &= (np.abs(x_fk - x) <= scale).all(axis=1)
    return q, ok


def singularity_margin(robot: Robot, q: npt.ArrayLike, x: npt.ArrayLike,
                       params: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
    """A dimensionless distance of each pose from singularities, in [0, 1].

    Pose columns of each unit are scaled by their RMS over the given poses
    (so millimetres and radians compare), then each constraint's row is
    divided by the length of its ∂f/∂pose row, so that all constraints weigh
    alike whatever their units.  Then

    * the inverse condition number of the normalised ∂f/∂pose is 0 at a
      type-II (forward kinematic) singularity, where the legs stop holding the
      end effector (for the PR-RR: X, O1 and O2 collinear);
    * the inverse condition number of the normalised ∂f/∂joints, with each
      joint column scaled by its RMS over the given poses, is 0 at a type-I
      (inverse kinematic) singularity, where two working modes meet.

    The margin is the smaller of the two; rows where either Jacobian is not
    finite get 0.
    """
    mech = robot.mechanism
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if len(q) == 0:
        return np.zeros(0)
    jx = mech.jacobian_pose(p, q, x)
    jq = mech.jacobian_joints(p, q, x)
    # pose coordinates of different units (mm, rad) made comparable: the columns of
    # each unit scaled by one RMS over the given poses (a single unit is untouched)
    units = [mech.units[n] for n in mech.pose]
    usable = np.isfinite(jx).all(axis=(1, 2))
    for unit in sorted(set(units)):
        c = [j for j, u in enumerate(units) if u == unit]
        rms = float(np.sqrt(np.mean(jx[usable][:, :, c] ** 2))) if usable.any() else 0.0
        jx[:, :, c] /= rms if rms > 0 else 1.0
    rows = np.linalg.norm(jx, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        jx_n = jx / rows
        jq_n = jq / rows
        finite = np.isfinite(jx_n).all(axis=(1, 2)) & np.isfinite(jq_n).all(axis=(1, 2))
        cols = np.sqrt(np.mean(np.where(finite[:, None, None], jq_n, 0.0) ** 2, axis=(0, 1)))
        jq_n = jq_n / np.where(cols > 0, cols, 1.0)
    margin = np.zeros(len(q))
    if finite.any():
        sx = np.linalg.svd(jx_n[finite], compute_uv=False)
        sq = np.linalg.svd(jq_n[finite], compute_uv=False)
        margin[finite] = np.minimum(sx[:, -1] / sx[:, 0], sq[:, -1] / sq[:, 0])
    return margin
