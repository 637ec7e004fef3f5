"""The fast Gauss-Newton loop: normal equations accumulated in chunks of poses.

Each iteration needs only these sums over the poses, whose size does not
depend on the number of poses N:

    JᵀJ (P, P),   Jᵀf (P,),   fᵀf

so the poses are walked in chunks (``chunk`` poses at a time, CHUNK by default)
and those sums are accumulated; nothing of size (N, m, P) is ever built.  The
generated ``linearize_sparse`` gives, per chunk, one array M whose rows are the
residuals and the nonzero partials (each less a constant factor); M Mᵀ holds
every product the sums need, and a fixed matrix built once from
``PARAMS_SPARSITY`` and ``SPARSE_ROW_SCALE`` picks them out and puts the
factors back.

The step is :func:`pmcalib.linalg.normal_equations_step` (one symmetric
eigensolve of the column-scaled JᵀJ) when that is well conditioned; otherwise the iteration is
redone by a tall-skinny QR of [J | f] over the same chunks and the SVD of its R
(:func:`pmcalib.linalg.least_squares_step`), which is as accurate as an SVD of
J itself and names the parameters the data cannot separate.

The stopping rule and the numbers reported are those of
:func:`pmcalib.calibrate`:  stop when ‖Δd‖ <= tol·(tol + ‖d‖); a step that
makes ‖f‖ grow (beyond rounding) or gives non-finite values raises
DivergedError.  The residual after the last, below-tolerance step is taken from
the linear model rather than from one more pass over the poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from pmcalib.errors import DivergedError, InputError
from pmcalib.linalg import (
    NORMAL_CONDITION_LIMIT,
    least_squares_step,
    normal_equations_step,
    qr_reduce,
)
from pmcalib.mechanisms import Mechanism, mechanism

#: Poses per chunk when accumulating the normal equations: small enough that the
#: generated code's temporaries (a few dozen arrays of CHUNK doubles) stay in cache,
#: large enough that the Python overhead per chunk is noise.
CHUNK = 20_000
#: Default of the stopping rule.
#: Stop when ‖Δd‖ <= STEP_TOLERANCE · (STEP_TOLERANCE + ‖d‖); calibrate uses it too.
STEP_TOLERANCE = 1e-6
MAX_ITERATIONS = 20


@dataclass(frozen=True)
class Solution:
    """What :func:`gauss_newton` found.

    ``history`` holds, per iteration k, (‖f(d_k)‖, ‖Δd_k‖); ``methods`` says how
    each step was solved ("normal" equations or "qr").
    """

    values: npt.NDArray[np.float64]
    history: tuple[tuple[float, float], ...]
    converged: bool
    stop_reason: str
    residual_norm: float
    singular_values: npt.NDArray[np.float64] = field(repr=False)
    methods: tuple[str, ...] = ()


_PICKS: dict[tuple, npt.NDArray[np.float64]] = {}


def _pick_matrix(sparsity: tuple[tuple[int, ...], ...], n: int, m: int,
                 row_scale: tuple[float, ...]) -> npt.NDArray[np.float64]:
    """The matrix taking M Mᵀ (flattened) to [JᵀJ (flattened), Jᵀf, fᵀf].

    M is the output of linearize_sparse: rows f_0..f_{m-1}, then one row per
    (constraint i, parameter j) with j in sparsity[i], row k divided by
    row_scale[k].  Entry (j, j') of JᵀJ sums the products of the rows (i, j)
    and (i, j') over constraints i, times their two scales.
    """
    key = (sparsity, n, m, row_scale)  # the generated tuples: hashed as they are
    if key not in _PICKS:
        owner = [i for i, cols in enumerate(sparsity) for _ in cols]
        param = [j for cols in sparsity for j in cols]
        rows = m + len(param)
        c = np.array(row_scale, dtype=np.float64)
        pick = np.zeros((n * n + n + 1, rows * rows))
        for a, (ia, ja) in enumerate(zip(owner, param, strict=True)):
            for b, (ib, jb) in enumerate(zip(owner, param, strict=True)):
                if ia == ib:  # partials of the same residual entry
                    pick[ja * n + jb, (m + a) * rows + (m + b)] += c[m + a] * c[m + b]
            pick[n * n + ja, (m + a) * rows + ia] += c[m + a] * c[ia]  # Jᵀf
        for i in range(m):
            pick[n * n + n, i * rows + i] = c[i] * c[i]  # fᵀf
        _PICKS[key] = pick
    return _PICKS[key]


class NormalEquations:
    """Accumulates JᵀJ, Jᵀf and fᵀf of one mechanism over chunks of poses.

    Parameters
    ----------
    mech : the mechanism
    joints, poses : (N, ·) arrays, validated by the caller
    chunk : poses per call of the generated code
    """

    def __init__(self, mech: Mechanism, joints: npt.NDArray[np.float64],
                 poses: npt.NDArray[np.float64], chunk: int = CHUNK) -> None:
        if chunk < 1:
            raise InputError(f"chunk must be at least 1 pose, got {chunk}")
        self.mech = mech
        q = np.ascontiguousarray(joints, dtype=np.float64)
        x = np.ascontiguousarray(poses, dtype=np.float64)
        self.n_poses = len(q)
        self.chunks = [(q[a:a + chunk], x[a:a + chunk]) for a in range(0, len(q), chunk)]
        self.n_params = n = len(mech.params)
        self.m = len(mech.constraint_names)
        self._sparse = mech.linearize_sparse
        self._pick = _pick_matrix(mech.params_sparsity, n, self.m, mech.sparse_row_scale)

    def accumulate(self, p: npt.NDArray[np.float64],
                   ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]:
        """(JᵀJ, Jᵀf, fᵀf) at parameters ``p`` over every pose."""
        n = self.n_params
        products = None
        for q, x in self.chunks:
            rows = self._sparse(p, q, x)
            if products is None:
                products = rows @ rows.T
            else:
                products += rows @ rows.T
        sums = self._pick @ products.reshape(-1)
        return sums[: n * n].reshape(n, n), sums[n * n: n * n + n], float(sums[-1])

    def qr(self, p: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64],
                                                       npt.NDArray[np.float64], float]:
        """(R_J, R_f, ρ) of the QR factorisation of [J | f], chunk after chunk."""
        n = self.n_params
        upper = None
        for q, x in self.chunks:
            f, jac = self.mech.linearize(p, q, x)
            block = np.empty((f.size, n + 1))
            block[:, :n] = jac.reshape(-1, n)
            block[:, n] = f.reshape(-1)
            upper = qr_reduce(upper, block)
        assert upper is not None
        return upper[:n, :n], upper[:n, n], float(abs(upper[n, n]))


def gauss_newton(
    mech: str | Mechanism,
    p0: npt.ArrayLike,
    joints: npt.ArrayLike,
    poses: npt.ArrayLike,
    *,
    max_iterations: int = MAX_ITERATIONS,
    step_tolerance: float = STEP_TOLERANCE,
    chunk: int = CHUNK,
    condition_limit: float = NORMAL_CONDITION_LIMIT,
) -> Solution:
    """Gauss-Newton from ``p0`` on the loop-closure residuals, in chunks of poses.

    The implicit formulation of :func:`pmcalib.calibrate` (every constraint
    residual weighs alike), with its stopping rule and its numbers.  Inputs are
    taken as given: ``pmcalib.calibrate`` validates them first.

    Parameters
    ----------
    mech : mechanism name or object
    p0 : (P,) starting parameters in PARAMS order
    joints : (N, len(JOINTS)) joint readings
    poses : (N, len(POSE)) measured poses
    chunk : poses per evaluation of the generated code (bounds the memory)
    condition_limit : largest condition number of the scaled JᵀJ solved by the
        normal equations;
        above it the step is taken by QR/SVD (0 forces QR/SVD throughout)

    Raises
    ------
    RankDeficientError : the data cannot tell some parameters apart (names them)
    DivergedError : a step made the residual grow or gave non-finite values
    """
    m = mechanism(mech)
    names = m.params
    d = np.array(p0, dtype=np.float64)
    normal = NormalEquations(m, joints, poses, chunk)
    jtj, jtf, ftf = normal.accumulate(d)
    norm = math.sqrt(ftf)
    history: list[tuple[float, float]] = []
    methods: list[str] = []
    converged = False
    reason = f"reached the maximum of {max_iterations} iterations"
    last = None
    singular = np.array([])
    for k in range(max_iterations):
        step = normal_equations_step(jtj, jtf, names, condition_limit)
        if step is not None:
            delta, last = step.delta, step
            methods.append("normal")
        else:
            r_j, r_f, _ = normal.qr(d)
            svd_step = least_squares_step(r_j, r_f, names)
            delta, last, singular = svd_step.delta, None, svd_step.singular_values
            methods.append("qr")
        d_new = d + delta
        step_norm = math.sqrt(float(delta @ delta))
        small = step_norm <= step_tolerance * (step_tolerance + math.sqrt(float(d @ d)))
        if small:
            # The last step: it is below tolerance (<= 1e-8·‖d‖ by default), so the
            # linear model ‖f + JΔ‖² = fᵀf + 2Δᵀ(Jᵀf) + Δᵀ(JᵀJ)Δ gives ‖f(d_new)‖ to
            # rounding (what it leaves out is second order in Δ): no evaluation.
            ftf_new = ftf + float(delta @ (2.0 * jtf + jtj @ delta))
            norm_new = math.sqrt(max(ftf_new, 0.0)) if math.isfinite(ftf_new) else math.nan
        else:
            jtj, jtf, ftf = normal.accumulate(d_new)
            norm_new = math.sqrt(ftf) if ftf >= 0 else math.nan
        history.append((norm, step_norm))
        if not (math.isfinite(norm_new) and math.isfinite(step_norm)):  # finite Δ, finite d
            raise DivergedError(f"iteration {k}: the step gave non-finite residuals; start "
                                "from values closer to the robot's geometry")
        if norm_new > norm * (1 + 1e-9) + 1e-12 and not small:
            raise DivergedError(
                f"iteration {k}: the residual grew from {norm:.6g} to {norm_new:.6g}; the "
                "initial values may be too far from the robot's geometry, or the "
                "measurements do not fit this mechanism and its modes"
            )
        d, norm = d_new, norm_new
        if small:
            converged = True
            reason = f"step below tolerance ({step_norm:.2g} <= {step_tolerance:g}·‖d‖)"
            break
    if last is not None:
        singular = last.singular_values
    return Solution(d, tuple(history), converged, reason, norm, singular, tuple(methods))
