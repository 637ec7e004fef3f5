"""Shared test helpers: random valid configurations of every generated mechanism."""

from __future__ import annotations

import numpy as np
import pytest

import pmcalib

MECHANISMS = pmcalib.available()


def perturbed(robot: pmcalib.Robot, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """The robot's nominal parameters moved by up to ~1 mm / 0.02 rad."""
    mech = robot.mechanism
    spread = np.array([0.02 if mech.units[n] == "rad" else 1.0 for n in mech.params])
    return robot.nominal + scale * spread * rng.uniform(-1, 1, size=len(spread))


def configurations(name: str, rng: np.random.Generator, n: int = 64, cond_max: float = 1e3):
    """(p, q, x, assembly): n valid poses of one parameter set, away from singularities.

    Poses are drawn in the robot's workspace, joints come from inverse
    kinematics in its working modes, and the pose is recomputed by forward
    kinematics on a perturbed parameter set; poses whose ∂f/∂pose or
    ∂f/∂joints is ill-conditioned are dropped.
    """
    robot = pmcalib.load_robot(name)
    mech = robot.mechanism
    p = perturbed(robot, rng)
    lo, hi = robot.workspace[:, 0], robot.workspace[:, 1]
    x0 = rng.uniform(lo, hi, size=(20 * n, len(lo)))
    q = mech.inverse_kinematics(robot.nominal, x0, np.array(robot.working, float))
    q = q[np.isfinite(q).all(axis=1)]
    x = mech.forward_kinematics(p, q, robot.assembly_arg)
    keep = np.isfinite(x).all(axis=1)
    q, x = q[keep], x[keep]
    jx = mech.jacobian_pose(p, q, x)
    jq = mech.jacobian_joints(p, q, x)
    good = (np.linalg.cond(jx) < cond_max) & (np.linalg.cond(jq) < cond_max)
    q, x = q[good][:n], x[good][:n]
    assert len(q) >= n // 2, f"{name}: too few valid random configurations"
    return p, q, x, robot.assembly_arg


@pytest.fixture(params=MECHANISMS)
def mech_name(request) -> str:
    return request.param
