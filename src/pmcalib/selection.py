"""Choosing calibration poses: the seed's workspace grid and analytic inverse kinematics."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from pmcalib.errors import InputError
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
    mech = robot.mechanism
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    q = mech.inverse_kinematics(p, x, np.array(robot.working, dtype=np.float64))
    ok = np.isfinite(q).all(axis=1)
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    with np.errstate(invalid="ignore"):
        ok &= ((q >= lo) & (q <= hi)).all(axis=1)
        x_fk = mech.forward_kinematics(p, q, robot.assembly_arg)
        scale = 1e-6 * (1.0 + np.abs(x).max(initial=1.0))
        ok &= (np.abs(x_fk - x) <= scale).all(axis=1)
    return q, ok
