"""The normal-equations step's eigenvectors, made only when asked for, are those of the
scaled normal equations its step and eigenvalues came from (answers, never times)."""

from __future__ import annotations

import numpy as np

from pmcalib.linalg import damped_step, normal_equations_step

NAMES = tuple(f"p{i}" for i in range(7))


def test_the_eigenvectors_made_on_demand_belong_to_the_step():
    rng = np.random.default_rng(11)
    jac = rng.normal(size=(80, 7)) * np.logspace(-3, 3, 7)
    r = rng.normal(size=80)
    step = normal_equations_step(jac.T @ jac, jac.T @ r, NAMES)
    assert step is not None
    a = (jac / step.scale).T @ (jac / step.scale)
    v = step.eigenvectors
    assert step.eigenvectors is v  # once
    np.testing.assert_allclose(v.T @ v, np.eye(7), atol=1e-12)
    np.testing.assert_allclose((v * step.eigenvalues) @ v.T, a, atol=1e-12)
    np.testing.assert_allclose(step.inverse, np.linalg.inv(a), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(step.delta * step.scale, -np.linalg.solve(a, jac.T @ r / step.scale),
                               rtol=1e-10, atol=1e-12)
    for lam in (1e-4, 1.0, 1e3):
        np.testing.assert_allclose(step.damped(jac.T @ jac, jac.T @ r, lam),
                                   damped_step(step.scale, jac.T @ jac, jac.T @ r, lam),
                                   rtol=1e-10, atol=1e-14)
