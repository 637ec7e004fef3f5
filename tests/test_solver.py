"""The fast solver gives the answers of the reference ones (answers, never times)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import configurations

import pmcalib
from pmcalib import calibration
from pmcalib.linalg import least_squares_step, normal_equations_step, qr_reduce
from pmcalib.selection import grid, reachable
from pmcalib.solver import NormalEquations, gauss_newton

NAMES = tuple(f"p{i}" for i in range(6))


def _problem(rng, rows=200, cols=6, condition=1.0, column_scales=None, noise=1e-3):
    """J (rows, cols) with singular values from 1 to 1/condition, and r near J's range."""
    u, _ = np.linalg.qr(rng.normal(size=(rows, cols)))
    v, _ = np.linalg.qr(rng.normal(size=(cols, cols)))
    s = np.logspace(0, -np.log10(condition), cols)
    jac = (u * s) @ v.T
    if column_scales is not None:
        jac = jac * column_scales
    r = jac @ rng.normal(size=cols) + noise * rng.normal(size=rows)
    return jac, r


def _lstsq(jac, r):
    return np.linalg.lstsq(jac, -r, rcond=None)[0]


def test_normal_equations_step_agrees_with_lstsq_when_well_conditioned():
    rng = np.random.default_rng(1)
    for condition in (1.0, 10.0, 1e3):
        jac, r = _problem(rng, condition=condition)
        step = normal_equations_step(jac.T @ jac, jac.T @ r, NAMES)
        assert step is not None
        np.testing.assert_allclose(step.delta, _lstsq(jac, r), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(step.condition, np.linalg.cond(jac / step.scale)**2, rtol=1e-6)
        np.testing.assert_allclose(step.singular_values,
                                   np.linalg.svd(jac / step.scale, compute_uv=False),
                                   rtol=1e-8)


def test_column_scaling_makes_mixed_units_harmless():
    # millimetres beside microradians: unscaled JᵀJ would have condition ~1e24
    rng = np.random.default_rng(2)
    jac, r = _problem(rng, condition=5.0, column_scales=np.logspace(-6, 6, 6))
    step = normal_equations_step(jac.T @ jac, jac.T @ r, NAMES)
    assert step is not None
    # accuracy is normwise in the scaled (dimensionless) coordinates, where each
    # parameter's share of the step is in proportion to its effect on the residual
    expected = _lstsq(jac, r)
    error = np.linalg.norm((step.delta - expected) * step.scale)
    assert error <= 1e-10 * np.linalg.norm(expected * step.scale)


def test_ill_conditioned_steps_go_to_qr_and_agree_with_lstsq():
    rng = np.random.default_rng(3)
    jac, r = _problem(rng, condition=1e7, noise=1e-9)
    assert normal_equations_step(jac.T @ jac, jac.T @ r, NAMES) is None
    upper = None
    for rows in np.array_split(np.column_stack([jac, r]), 7):  # chunk by chunk
        upper = qr_reduce(upper, rows)
    step = least_squares_step(upper[:6, :6], upper[:6, 6], NAMES)
    expected = _lstsq(jac, r)
    np.testing.assert_allclose(step.delta, expected, rtol=1e-6)
    # the whole-J SVD step agrees too, and so do the singular values
    direct = least_squares_step(jac, r, NAMES)
    np.testing.assert_allclose(step.singular_values, direct.singular_values, rtol=1e-6)


def test_rank_deficiency_is_named_on_either_path():
    rng = np.random.default_rng(4)
    jac, r = _problem(rng)
    jac[:, 2] = 0.0
    with pytest.raises(pmcalib.RankDeficientError, match="p2"):
        normal_equations_step(jac.T @ jac, jac.T @ r, NAMES)
    jac, r = _problem(rng)
    jac[:, 4] = 2.0 * jac[:, 1]
    assert normal_equations_step(jac.T @ jac, jac.T @ r, NAMES) is None
    upper = qr_reduce(None, np.column_stack([jac, r]))
    with pytest.raises(pmcalib.RankDeficientError, match="p1.*p4|p4.*p1"):
        least_squares_step(upper[:6, :6], upper[:6, 6], NAMES)


def test_qr_reduce_with_fewer_rows_than_columns_so_far():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(30, 5))
    upper = None
    for rows in np.array_split(a, 15):  # two rows at a time
        upper = qr_reduce(upper, rows)
    np.testing.assert_allclose(np.abs(upper), np.abs(np.linalg.qr(a, mode="r")), atol=1e-12)


def test_linearize_sparse_holds_the_residuals_and_nonzero_partials(mech_name):
    rng = np.random.default_rng(6)
    p, q, x, _ = configurations(mech_name, rng)
    mech = pmcalib.mechanism(mech_name)
    scale = np.asarray(mech.sparse_row_scale, dtype=float)
    rows = mech.linearize_sparse(p, q, x) * scale[:, None]  # the factors put back
    f, jac = mech.linearize(p, q, x)
    sparsity = mech.params_sparsity
    m = len(mech.constraint_names)
    assert rows.shape == (m + sum(map(len, sparsity)), len(q))
    np.testing.assert_allclose(rows[:m].T, f, rtol=1e-12, atol=1e-9)
    k = m
    for i, cols in enumerate(sparsity):
        np.testing.assert_allclose(rows[k:k + len(cols)].T, jac[:, i, cols], rtol=1e-12,
                                   atol=1e-9)
        k += len(cols)
        others = [j for j in range(len(mech.params)) if j not in cols]
        assert np.all(jac[:, i, others] == 0)


def test_chunked_normal_equations_equal_the_unchunked_ones(mech_name):
    rng = np.random.default_rng(7)
    p, q, x, _ = configurations(mech_name, rng, n=200)
    p = p + 0.01  # off the poses' own parameters, so that f (and Jᵀf) is not rounding
    mech = pmcalib.mechanism(mech_name)
    f, jac = mech.linearize(p, q, x)
    jm, r = jac.reshape(len(r_ := f.reshape(-1)), -1), r_
    whole = NormalEquations(mech, q, x, chunk=len(q)).accumulate(p)
    for chunk in (1, 7, 64):
        parts = NormalEquations(mech, q, x, chunk=chunk).accumulate(p)
        for a, b in zip(parts, whole, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(whole[0], jm.T @ jm, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(whole[1], jm.T @ r, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(whole[2], r @ r, rtol=1e-12)


def _default_measurements(step=6.5, seed=0):
    robot = pmcalib.default_robot()
    q, ok = reachable(robot, grid(robot, step))
    meas = pmcalib.simulate(robot, q[ok], noise_std=0.05, seed=seed)
    return robot, meas


def test_solver_gives_the_reference_loop_numbers(monkeypatch):
    robot, meas = _default_measurements()
    args = (robot.mechanism, robot.nominal, meas.joints, meas.poses)
    fast = pmcalib.calibrate(*args, formulation="implicit")
    bare = pmcalib.calibrate(*args, formulation="implicit", statistics=False)
    monkeypatch.setattr(calibration, "FAST_SOLVER", False)
    slow = pmcalib.calibrate(*args, formulation="implicit")
    np.testing.assert_array_equal(bare.values, fast.values)
    assert bare.covariance is None
    np.testing.assert_allclose(fast.std_errors, slow.std_errors, rtol=1e-6)
    assert fast.converged and slow.converged
    assert fast.iterations == slow.iterations
    np.testing.assert_allclose(fast.values, slow.values, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(fast.residual_norm, slow.residual_norm, rtol=1e-12)
    for a, b in zip(fast.history, slow.history, strict=True):
        np.testing.assert_allclose(a.residual_norm, b.residual_norm, rtol=1e-10)
        np.testing.assert_allclose(a.step_norm, b.step_norm, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(fast.singular_values, slow.singular_values, rtol=1e-8)


def test_large_n_path_gives_the_small_n_parameters():
    robot = pmcalib.default_robot()
    rng = np.random.default_rng(8)
    lo, hi = robot.workspace[:, 0], robot.workspace[:, 1]
    q, ok = reachable(robot, rng.uniform(lo, hi, size=(8000, 2)))
    meas = pmcalib.simulate(robot, q[ok], noise_std=0.05, seed=9)
    one = gauss_newton(robot.mechanism, robot.nominal, meas.joints, meas.poses)
    many = gauss_newton(robot.mechanism, robot.nominal, meas.joints, meas.poses, chunk=333)
    assert len(meas) > 1500 and one.converged and many.converged
    assert len(one.history) == len(many.history)
    np.testing.assert_allclose(many.values, one.values, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(many.residual_norm, one.residual_norm, rtol=1e-12)


def test_qr_path_gives_the_cholesky_parameters():
    robot, meas = _default_measurements(step=9.0, seed=3)
    chol = gauss_newton(robot.mechanism, robot.nominal, meas.joints, meas.poses)
    qr = gauss_newton(robot.mechanism, robot.nominal, meas.joints, meas.poses, chunk=50,
                      condition_limit=0.0)
    assert set(chol.methods) == {"normal"} and set(qr.methods) == {"qr"}
    np.testing.assert_allclose(qr.values, chol.values, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(qr.singular_values, chol.singular_values, rtol=1e-8)


def test_solver_raises_on_divergence_and_rank_deficiency():
    robot, meas = _default_measurements(step=9.0)
    wild = robot.nominal.copy()
    wild[robot.mechanism.params.index("P1y")] = 500.0  # half a metre off
    with pytest.raises(pmcalib.DivergedError, match="residual grew"):
        gauss_newton(robot.mechanism, wild, meas.joints, meas.poses, max_iterations=50)
    # one pose repeated: the data cannot separate the parameters
    q = np.repeat(meas.joints[:1], 40, axis=0)
    x = np.repeat(meas.poses[:1], 40, axis=0)
    with pytest.raises(pmcalib.RankDeficientError):
        gauss_newton(robot.mechanism, robot.nominal, q, x)


def test_statistics_in_chunks_equal_the_in_memory_ones(monkeypatch):
    """Above CHUNK poses the fast path computes the covariance, σ, outliers and
    identifiability chunk by chunk (QR of J, accumulated meat); they are those of
    the in-memory computation."""
    import pmcalib.calibration as cal

    robot, meas = _default_measurements(step=4.0, seed=8)
    args = (robot.mechanism, robot.nominal, meas.joints, meas.poses)
    monkeypatch.setattr(cal, "CHUNK", 10**9)
    whole = pmcalib.calibrate(*args, formulation="implicit")
    monkeypatch.setattr(cal, "CHUNK", 97)  # many chunks, the last one short
    parts = pmcalib.calibrate(*args, formulation="implicit")
    assert len(meas.joints) > 5 * 97
    np.testing.assert_array_equal(parts.values, whole.values)
    np.testing.assert_allclose(parts.covariance, whole.covariance, rtol=1e-9,
                               atol=1e-12 * np.abs(whole.covariance).max())
    assert parts.sigma == pytest.approx(whole.sigma, rel=1e-12)
    assert parts.residual_norm == pytest.approx(whole.residual_norm, rel=1e-12)
    np.testing.assert_array_equal(parts.outliers, whole.outliers)
    a, b = parts.identifiability, whole.identifiability
    assert a.rows == b.rows and a.rank == b.rank
    np.testing.assert_allclose(a.singular_values, b.singular_values, rtol=1e-10)
    np.testing.assert_allclose(a.singular_values_raw, b.singular_values_raw, rtol=1e-10)
    np.testing.assert_allclose(a.scale, b.scale, rtol=1e-12)


@pytest.mark.parametrize("options", [
    {"formulation": "weighted"},
    {"formulation": "explicit", "loss": "huber"},
    {"formulation": "weighted", "loss": "cauchy", "fix": ["gamma2"],
     "pose_std": 0.05, "joint_std": [0.01, 0.0005]},
])
def test_the_general_loop_in_chunks_gives_the_in_memory_numbers(monkeypatch, options):
    """The general loop (every formulation, robust losses, fixed parameters, joint
    noise) walks the poses in chunks of CHUNK; many chunks give what one does."""
    import pmcalib.calibration as cal

    robot, meas = _default_measurements(step=8.0, seed=9)
    args = (robot.mechanism, robot.nominal, meas.joints, meas.poses)
    options = {**options, "assembly": robot.assembly_arg}
    monkeypatch.setattr(cal, "CHUNK", 10**9)
    whole = pmcalib.calibrate(*args, **options)
    monkeypatch.setattr(cal, "CHUNK", 61)
    parts = pmcalib.calibrate(*args, **options)
    assert len(meas.joints) > 2 * 61  # three chunks, the last one short
    assert [it.method for it in parts.history] == [it.method for it in whole.history]
    np.testing.assert_allclose(parts.values, whole.values, rtol=1e-11, atol=1e-10)
    np.testing.assert_allclose(parts.covariance, whole.covariance, rtol=1e-8,
                               atol=1e-10 * np.abs(whole.covariance).max())
    assert parts.sigma == pytest.approx(whole.sigma, rel=1e-9)
    np.testing.assert_array_equal(parts.outliers, whole.outliers)
    np.testing.assert_allclose(parts.identifiability.singular_values,
                               whole.identifiability.singular_values, rtol=1e-9)


def test_linearize_full_adds_the_nonzero_pose_and_joint_partials(mech_name):
    rng = np.random.default_rng(8)
    p, q, x, _ = configurations(mech_name, rng)
    mech = pmcalib.mechanism(mech_name)
    full = mech.linearize_full(p, q, x)
    sparse = mech.linearize_sparse(p, q, x)
    np.testing.assert_array_equal(full[: len(sparse)], sparse)  # the same statements
    k = len(sparse)
    for jac, sparsity in ((mech.jacobian_pose(p, q, x), mech.pose_sparsity),
                          (mech.jacobian_joints(p, q, x), mech.joints_sparsity)):
        for i, cols in enumerate(sparsity):
            np.testing.assert_allclose(full[k:k + len(cols)].T, jac[:, i, cols], rtol=1e-12,
                                       atol=1e-9)
            k += len(cols)
            others = [j for j in range(jac.shape[2]) if j not in cols]
            assert np.all(jac[:, i, others] == 0)
    assert k == len(full)
