"""The peer of benchmark 8: a coordinate descent as Klipper documents its delta calibration.

Written from the published description of the algorithm (not from its code): every
parameter starts with a step of 1 (mm, or degrees for an angle); a step that lowers
the error, tried up and then down, is kept and grows by 1.1, else the parameter stays
and its step shrinks by 0.9; it stops when the steps sum below 1e-5.  The error is
the sum of the squared differences between the probed heights and the nozzle's z that
the trial parameters' forward kinematics gives at the probed stable positions.
"""

from __future__ import annotations

import math

import numpy as np

START_STEP = 1.0
GROW, SHRINK = 1.1, 0.9
STOP = 1e-5
MAX_EVALUATIONS = 200_000


def coordinate_descent(error, start, *, max_evaluations: int = MAX_EVALUATIONS):
    """(best point, its error, passes over the parameters, error evaluations)."""
    x = np.array(start, dtype=np.float64)
    steps = np.full(len(x), START_STEP)
    best = error(x)
    passes = evaluations = 0
    while steps.sum() >= STOP and evaluations < max_evaluations:
        passes += 1
        for i in range(len(x)):
            for sign in (1.0, -1.0):
                trial = x.copy()
                trial[i] += sign * steps[i]
                e = error(trial)
                evaluations += 1
                if e < best:
                    x, best = trial, e
                    steps[i] *= GROW
                    break
            else:
                steps[i] *= SHRINK
    return x, best, passes, evaluations


def height_error(mech, base, free, angles, q, heights, assembly):
    """The error function over the free parameters (angles in degrees, as Klipper's)."""
    def error(v):
        d = base.copy()
        d[free] = [math.radians(a) if f in angles else a for a, f in zip(v, free, strict=True)]
        z = mech.forward_kinematics(d, q, assembly)[:, 2]
        r = z - heights
        return float(r @ r) if np.isfinite(r).all() else math.inf
    return error
