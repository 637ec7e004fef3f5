"""Closed-form kinematics: constraints vanish at FK poses, IK∘FK round trips, NaN rows."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from conftest import MECHANISMS, configurations, perturbed
from hypothesis import given, settings
from hypothesis import strategies as st

import pmcalib


def _all_signs(n):
    return [np.array(s, dtype=float) for s in itertools.product((1.0, -1.0), repeat=n)]


def _angle_diff(a, b):
    return np.pi - np.mod(np.pi - (a - b), 2 * np.pi)


@pytest.mark.parametrize("name", MECHANISMS)
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_constraints_vanish_at_forward_kinematics_in_every_assembly_mode(name, seed):
    rng = np.random.default_rng(seed)
    robot = pmcalib.load_robot(name)
    mech = robot.mechanism
    p = perturbed(robot, rng)
    _, q, _, _ = configurations(name, rng)
    for asm in _all_signs(len(mech.assembly_modes)):
        arg = float(asm[0]) if len(asm) == 1 else asm
        x = mech.forward_kinematics(p, q, arg)
        ok = np.isfinite(x).all(axis=1)
        assert ok.any()
        f = mech.constraints(p, q[ok], x[ok])
        assert np.abs(f).max() < 1e-8


@pytest.mark.parametrize("name", MECHANISMS)
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_inverse_of_forward_returns_the_joints_in_its_working_mode(name, seed):
    rng = np.random.default_rng(seed)
    robot = pmcalib.load_robot(name)
    mech = robot.mechanism
    p, q, x, _ = configurations(name, rng)
    # in the robot's own working modes the IK must give back the joints it came from
    q_back = mech.inverse_kinematics(p, x, np.array(robot.working, float))
    diff = q_back - q
    for j, joint in enumerate(mech.joints):
        if joint in mech.angles:
            diff[:, j] = _angle_diff(q_back[:, j], q[:, j])
    assert np.abs(diff).max() < 1e-8
    # and every working mode gives joints that satisfy the constraints
    for w in _all_signs(len(mech.working_modes)):
        qw = mech.inverse_kinematics(p, x, w)
        ok = np.isfinite(qw).all(axis=1)
        assert np.abs(mech.constraints(p, qw[ok], x[ok])).max() < 1e-8


@pytest.mark.parametrize("name", MECHANISMS)
def test_unreachable_inputs_give_nan_rows_without_warnings(name):
    robot = pmcalib.load_robot(name)
    mech = robot.mechanism
    size = np.abs(robot.workspace).max()
    far = np.full((3, len(mech.pose)), 100.0 * size)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        q = mech.inverse_kinematics(robot.nominal, far, np.array(robot.working, float))
    assert q.shape == (3, len(mech.joints))
    assert np.isnan(q).all()
    # joints that pull the legs apart further than the links reach
    q_far = np.tile(robot.joint_limits[:, 1], (2, 1)) * 50.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x = mech.forward_kinematics(robot.nominal, q_far, robot.assembly_arg)
    rows = ~np.isfinite(x).all(axis=1)
    assert np.isnan(x[rows]).all()  # a row is either all NaN or all finite


def test_prrr_assembly_mode_is_the_sign_of_the_cross_product():
    """DESIGN.md: assembly = sign of z of (O2 − O1) × (X − O1)."""
    robot = pmcalib.default_robot()
    mech = robot.mechanism
    _, q, _, _ = configurations("prrr", np.random.default_rng(5))
    for sigma in (1.0, -1.0):
        x = mech.forward_kinematics(robot.nominal, q, sigma)
        pts = dict(zip(mech.DRAWING_POINTS,
                       np.moveaxis(mech.drawing_points(robot.nominal, q, x), 1, 0), strict=True))
        a, b = pts["O2"] - pts["O1"], pts["X"] - pts["O1"]
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        ok = np.isfinite(cross)
        assert np.all(np.sign(cross[ok]) == sigma)


def test_ik_angles_are_wrapped():
    robot = pmcalib.default_robot()
    mech = robot.mechanism
    _, _, x, _ = configurations("prrr", np.random.default_rng(11))
    for w in _all_signs(2):
        q = mech.inverse_kinematics(robot.nominal, x, w)
        t = q[np.isfinite(q[:, 1]), 1]
        assert np.all((t > -np.pi) & (t <= np.pi))
