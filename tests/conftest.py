"""Shared test helpers: random valid configurations of every generated mechanism."""

from __future__ import annotations

import numpy as np
import pytest

import pmcalib
from pmcalib import kinematics
from pmcalib.selection import singularity_margin

MECHANISMS = pmcalib.available()


def perturbed(robot: pmcalib.Robot, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """The robot's nominal parameters moved by up to ~1 mm / 0.02 rad."""
    mech = robot.mechanism
    spread = np.where(mech.angle_mask(mech.params), 0.02, 1.0)
    return robot.nominal + scale * spread * rng.uniform(-1, 1, size=len(spread))


def configurations(name: str, rng: np.random.Generator, n: int = 64, margin: float = 0.1):
    """(p, q, x, assembly): n valid poses of one parameter set, away from singularities.

    Poses are drawn in the robot's workspace, joints come from inverse
    kinematics in its working modes on a perturbed parameter set, and only
    poses that forward kinematics in its assembly mode gives back are kept
    (pmcalib.kinematics: the closed forms, or Newton's method from the robot's
    reference configuration where the mechanism has none); poses closer to a
    singularity than ``margin`` (pmcalib.selection.singularity_margin) are
    dropped.
    """
    robot = pmcalib.load_robot(name)
    p = perturbed(robot, rng)
    lo, hi = robot.workspace[:, 0], robot.workspace[:, 1]
    x0 = rng.uniform(lo, hi, size=(20 * n, len(lo)))
    q = kinematics.inverse_kinematics(robot, p, x0)
    x = kinematics.forward_kinematics(robot, p, q)
    # keep poses that are in the robot's assembly mode as well as its working modes
    keep = np.isfinite(x).all(axis=1) & (np.abs(x - x0) < 1e-6).all(axis=1)
    q, x = q[keep], x[keep]
    good = singularity_margin(robot, q, x, p) > margin
    q, x = q[good][:n], x[good][:n]
    assert len(q) >= n // 2, f"{name}: too few valid random configurations"
    return p, q, x, robot.assembly_arg


@pytest.fixture(params=MECHANISMS)
def mech_name(request) -> str:
    return request.param
