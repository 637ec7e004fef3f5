"""Calibration: Gauss-Newton on one of three formulations of the residuals.

    d_{k+1} = d_k + Δd_k,   Δd_k = argmin ‖J(d_k) Δd + r(d_k)‖

with r the residuals of every pose stacked into one vector and J = ∂r/∂d
built from the generated Jacobians.  The formulations:

``implicit``
    r = f(d, q, x), the raw loop-closure residuals (the seed's method).  They
    weigh poses unequally: f = |X − O|² − l² is the biased Kåsa circle fit.
``weighted`` (default)
    r_i = L_i⁻¹ f_i with L_i L_iᵀ = J_x Σ_x J_xᵀ + J_q Σ_q J_qᵀ, the linearised
    covariance of pose i's constraints under the pose (and joint) noise,
    recomputed as d changes: the errors-in-variables implicit loop method
    (Wampler, Hollerbach and Arai 1995).  To first order it is the maximum
    likelihood estimate, and it needs no forward kinematics.
``explicit``
    r_i = x̂_i(d, q_i) − x_i, the position error of the forward kinematics
    (closed form in the robot's assembly mode, or Newton's method on the
    constraints from the measured pose), with J = −(∂f/∂x)⁻¹ ∂f/∂d.

A step that does not lower the cost falls back to Levenberg-Marquardt damping
(recorded in the history).  Robust losses (``huber``, ``cauchy``) reweight
each pose by its standardised residual norm (iteratively reweighted least
squares, with a robust scale).  Parameters may be held at their initial
values (``fix``).  The result carries the covariance of the estimate, the
standard errors, 95% intervals and the correlation matrix, and what the
singular values of J say about identifiability.  Nothing here knows any
mechanism.

The poses are walked in chunks (pmcalib.solver.CHUNK): each pass keeps only the
normal equations JᵀWJ, JᵀWr and a number or two per pose, the step is taken from
them when well conditioned (else from the SVD of the R of a QR of the weighted J,
built chunk by chunk), and the statistics come from that R and accumulated sums,
so memory is bounded by the chunk, not by the number of poses.  The implicit
formulation with least squares and nothing fixed goes to pmcalib.solver, whose
generated sparse kernel is faster still.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from pmcalib.errors import (
    CalibrationError,
    DivergedError,
    InputError,
    RankDeficientError,
    SingularPoseError,
)
from pmcalib.linalg import least_squares_step, normal_equations_step, qr_reduce
from pmcalib.mechanisms import Mechanism, mechanism
from pmcalib.solver import CHUNK, MAX_ITERATIONS, STEP_TOLERANCE, gauss_newton
from pmcalib.stats import (
    Z95,
    Identifiability,
    chi2_quantile,
    correlation,
    explicit_jacobians,
    identifiability_from_r,
)

#: calibrate() runs the implicit formulation with the linear loss through
#: pmcalib.solver.gauss_newton (normal equations in chunks; same stopping rule,
#: same numbers); False runs the general loop (the tests compare the two).
FAST_SOLVER = True

FORMULATIONS = ("implicit", "weighted", "explicit")
DEFAULT_FORMULATION = "weighted"
LOSSES = ("linear", "huber", "cauchy")
#: Tuning constants of the robust losses (95% efficiency at the normal distribution).
HUBER_K = 1.345
CAUCHY_C = 2.3849
#: A pose is an outlier when its standardised residual norm is so large that,
#: among N clean poses, one that large would turn up with probability
#: OUTLIER_FALSE_ALARM only (the χ quantile at 1 − OUTLIER_FALSE_ALARM/N).
OUTLIER_FALSE_ALARM = 0.01
#: Levenberg-Marquardt: the first damping tried, its growth, and the give-up point
#: (in column-scaled coordinates, where JᵀJ has a unit diagonal).
LM_START = 1e-4
LM_GROWTH = 10.0
LM_MAX = 1e12


@dataclass(frozen=True)
class Iteration:
    """One step: the residual norm ‖r(d_k)‖ before it and ‖Δd_k‖.

    ``method`` is ``"gauss-newton"`` or ``"levenberg-marquardt"`` (a Gauss-Newton
    step raised the cost, so it was damped by ``damping`` λ); ``scale`` is the
    robust scale used to weigh the poses (None for the linear loss).
    """

    iteration: int
    residual_norm: float
    step_norm: float
    method: str = "gauss-newton"
    damping: float = 0.0
    scale: float | None = None

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {"iteration": self.iteration, "residual_norm": self.residual_norm,
                "step_norm": self.step_norm, "method": self.method,
                "damping": self.damping, "scale": self.scale}


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated parameters, how sure they are, the history and why the solve stopped.

    ``covariance`` (P, P) is in PARAMS order with zero rows and columns for
    parameters held fixed; ``sigma`` is the noise scale it was computed with
    (given, or estimated from the residuals: the RMS standardised residual for
    the linear loss, a robust scale otherwise), in mm when ``pose_std`` was not
    given and in multiples of it when it was.  ``outliers`` are the input rows
    whose standardised residual norm is beyond what noise explains;
    ``weights`` the final robust weight of every row.
    """

    mechanism: Mechanism
    initial: npt.NDArray[np.float64]
    values: npt.NDArray[np.float64]
    history: tuple[Iteration, ...]
    converged: bool
    stop_reason: str
    residual_norm: float
    n_poses: int
    singular_values: npt.NDArray[np.float64] = field(repr=False)
    formulation: str = DEFAULT_FORMULATION
    loss: str = "linear"
    fixed: tuple[str, ...] = ()
    covariance: npt.NDArray[np.float64] | None = field(default=None, repr=False)
    sigma: float = math.nan
    sigma_given: bool = False
    variance_factor: float = math.nan
    outliers: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    weights: npt.NDArray[np.float64] | None = field(default=None, repr=False)
    identifiability: Identifiability | None = field(default=None, repr=False)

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

    @property
    def std_errors(self) -> npt.NDArray[np.float64]:
        """Standard error of every parameter (0 for those held fixed)."""
        if self.covariance is None:
            return np.full(len(self.values), np.nan)
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    @property
    def intervals(self) -> npt.NDArray[np.float64]:
        """(P, 2) 95% confidence intervals, value ± 1.96 standard errors."""
        se = self.std_errors
        return np.stack([self.values - Z95 * se, self.values + Z95 * se], axis=1)

    @property
    def correlation(self) -> npt.NDArray[np.float64]:
        if self.covariance is None:
            return np.full((len(self.values),) * 2, np.nan)
        return correlation(self.covariance)

    def as_dict(self) -> dict:
        names = self.mechanism.params
        se = self.std_errors
        ci = self.intervals
        out = {
            "mechanism": self.mechanism.name,
            "formulation": self.formulation,
            "loss": self.loss,
            "parameters": self.parameters,
            "initial": self.initial_parameters,
            "fixed": list(self.fixed),
            "std_errors": dict(zip(names, map(float, se), strict=True)),
            "intervals_95": {n: [float(a), float(b)] for n, (a, b) in zip(names, ci,
                                                                          strict=True)},
            "correlation": {"parameters": list(names),
                            "matrix": self.correlation.tolist()},
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "sigma": self.sigma,
            "sigma_given": self.sigma_given,
            "variance_factor": self.variance_factor,
            "outliers": [int(i) for i in self.outliers],
            "converged": self.converged,
            "stop_reason": self.stop_reason,
            "iterations": [it.as_dict() for it in self.history],
            "n_poses": self.n_poses,
            "residual_norm": self.residual_norm,
            "residual_rms": self.residual_rms,
            "units": {n: self.mechanism.units[n] for n in names},
        }
        if self.identifiability is not None:
            out["identifiability"] = self.identifiability.as_dict()
        return out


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
    finite = np.isfinite(vec)
    if not finite.all():
        bad = [n for n, ok in zip(mech.params, finite, strict=True) if not ok]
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


def fixed_mask(mech: Mechanism, fix: Iterable[str] | str | None) -> npt.NDArray[np.bool_]:
    """Boolean mask of the parameters held at their initial values."""
    if fix is None:
        return np.zeros(len(mech.params), bool)
    names = [n.strip() for n in fix.split(",")] if isinstance(fix, str) else list(fix)
    mask = np.zeros(len(mech.params), bool)
    for n in names:
        if n not in mech.params:
            raise InputError(f"fix: mechanism {mech.name} has no parameter {n!r} "
                             f"(parameters: {', '.join(mech.params)})")
        mask[mech.params.index(n)] = True
    if mask.all():
        raise InputError("fix: every parameter is held fixed; nothing is left to calibrate")
    return mask


def _std_vector(value: float | npt.ArrayLike | None, names: tuple[str, ...],
                what: str) -> npt.NDArray[np.float64] | None:
    if value is None:
        return None
    if isinstance(value, Mapping):
        for n in value:
            if n not in names:
                raise InputError(f"{what}: unknown name {n!r} (expected {', '.join(names)})")
        vec = np.array([float(value.get(n, 0.0)) for n in names])
    else:
        vec = np.broadcast_to(np.asarray(value, dtype=np.float64), (len(names),)).copy() \
            if np.ndim(value) == 0 else np.asarray(value, dtype=np.float64)
    if vec.shape != (len(names),) or not np.isfinite(vec).all() or np.any(vec < 0):
        raise InputError(f"{what}: expected a non-negative value or {len(names)} values for "
                         f"{', '.join(names)}; got {value!r}")
    return vec


# --- The residuals of each formulation ---------------------------------------------


@dataclass(frozen=True)
class Model:
    """How to compute the residuals of one formulation on one data set.

    ``evaluate(d)`` returns r (N, k), J (N, k, P) and the relative covariance of
    each pose's residuals C (N, k, k), or None when r is already whitened
    (weighted, explicit).  Rows that cannot be evaluated are NaN.
    """

    mech: Mechanism
    formulation: str
    q: npt.NDArray[np.float64]
    x: npt.NDArray[np.float64]
    pose_var: npt.NDArray[np.float64]  # (n,) variance of each pose coordinate
    joint_var: npt.NDArray[np.float64] | None  # (J,) or None
    assembly: object = None

    def constraint_covariance(self, d: npt.NDArray[np.float64], x: npt.NDArray[np.float64],
                              ) -> npt.NDArray[np.float64]:
        jx = self.mech.jacobian_pose(d, self.q, x)
        cov = (jx * self.pose_var) @ jx.transpose(0, 2, 1)
        if self.joint_var is not None:
            jq = self.mech.jacobian_joints(d, self.q, x)
            cov += (jq * self.joint_var) @ jq.transpose(0, 2, 1)
        return cov

    def evaluate(self, d: npt.NDArray[np.float64],
                 d_weights: npt.NDArray[np.float64] | None = None):
        """r, J and C at ``d``; the whitening weights are those at ``d_weights``
        (default ``d``), so that a step can be judged with the weights frozen."""
        m = self.mech
        dw = d if d_weights is None else d_weights
        if self.formulation == "implicit":
            f, jac = m.linearize(d, self.q, self.x)
            return f, jac, self.constraint_covariance(dw, self.x)
        if self.formulation == "weighted":
            f, jac = m.linearize(d, self.q, self.x)
            cov = self.constraint_covariance(dw, self.x)
            return _whiten(cov, f, jac)
        x_hat = self.predict(d)
        gp, gq = explicit_jacobians(m, d, self.q, x_hat)
        cov = np.broadcast_to(np.diag(self.pose_var), gp.shape[:2] + (gp.shape[1],)).copy()
        if self.joint_var is not None:
            if d_weights is not None:
                _, gq = explicit_jacobians(m, dw, self.q, self.predict(dw))
            cov += (gq * self.joint_var) @ gq.transpose(0, 2, 1)
        return _whiten(cov, x_hat - self.x, gp)

    def predict(self, d: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Poses x̂(d, q) of the forward kinematics (NaN rows where it fails)."""
        m = self.mech
        if self.assembly is not None and m.has_forward_kinematics:
            return m.forward_kinematics(d, self.q, self.assembly)
        return newton_forward_kinematics(m, d, self.q, self.x)


#: Poses whose row-normalised ∂f/∂pose has a reciprocal condition number below this are
#: at a singularity: the weighted and explicit formulations cannot use them.
SINGULAR_RCOND = 1e-9


def pose_condition(m: Mechanism, d: npt.NDArray[np.float64], q: npt.NDArray[np.float64],
                   x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Reciprocal condition number of ∂f/∂pose at each pose, rows scaled to unit length
    (0 at a type-II singularity, NaN where it cannot be evaluated)."""
    jx = m.jacobian_pose(d, q, x)
    with np.errstate(invalid="ignore", divide="ignore"):
        jx = jx / np.linalg.norm(jx, axis=2, keepdims=True)
        out = np.full(len(jx), np.nan)
        ok = np.isfinite(jx).all(axis=(1, 2))
        if ok.any():
            s = np.linalg.svd(jx[ok], compute_uv=False)
            out[ok] = s[:, -1] / s[:, 0]
    return out


def _whiten(cov, r, jac):
    """L⁻¹ r and L⁻¹ J for L Lᵀ = cov, per pose; NaN rows where cov is not positive.

    Two constraints per pose (the planar mechanisms) take the closed form of the
    2 × 2 Cholesky factor, a dozen array operations over all poses at once; other
    sizes the batched LAPACK routines (the same numbers, several times slower)."""
    if r.shape[1] == 2:
        return _whiten_2(cov, r, jac)
    return _whiten_lapack(cov, r, jac)


def _whiten_2(cov, r, jac):
    c00, c01, c11 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    out_r, out_j = np.empty_like(r), np.empty_like(jac)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        trace, det = c00 + c11, c00 * c11 - c01 * c01
        # positive definite, and not within rounding of singular (the eigenvalue
        # ratio, ≈ det / trace², above 1e-14, as in _whiten_lapack)
        good = (c00 > 0) & (det > 1e-14 * trace * trace) & np.isfinite(r).all(axis=1) \
            & np.isfinite(jac).all(axis=(1, 2)) & np.isfinite(trace)
        inv_a = 1.0 / np.sqrt(c00)  # L = [[a, 0], [b, c]], b = c01 / a
        b = c01 * inv_a
        inv_c = 1.0 / np.sqrt(det / c00)
        # y0 = v0 / a, y1 = (v1 - b y0) / c, for v = r and for every column of J
        np.multiply(r[:, 0], inv_a, out=out_r[:, 0])
        np.multiply(r[:, 1] - b * out_r[:, 0], inv_c, out=out_r[:, 1])
        np.multiply(jac[:, 0], inv_a[:, None], out=out_j[:, 0])
        np.multiply(jac[:, 1] - b[:, None] * out_j[:, 0], inv_c[:, None], out=out_j[:, 1])
    out_r[~good] = np.nan
    out_j[~good] = np.nan
    return out_r, out_j, None


def _whiten_lapack(cov, r, jac):
    n, k = r.shape
    out_r = np.full_like(r, np.nan)
    out_j = np.full_like(jac, np.nan)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(cov).all(axis=(1, 2)) & np.isfinite(r).all(axis=1) \
            & np.isfinite(jac).all(axis=(1, 2))
        if good.any():
            w = np.linalg.eigvalsh(cov[good])
            ok = w[:, 0] > 1e-14 * np.maximum(w[:, -1], np.finfo(float).tiny)
            idx = np.flatnonzero(good)[ok]
            good[:] = False
            good[idx] = True
    if good.any():
        chol = np.linalg.cholesky(cov[good])
        rhs = np.concatenate([r[good][:, :, None], jac[good]], axis=2)
        sol = np.linalg.solve(chol, rhs)
        out_r[good] = sol[:, :, 0]
        out_j[good] = sol[:, :, 1:]
    return out_r, out_j, None


def newton_forward_kinematics(mech: Mechanism, d: npt.ArrayLike, q: npt.ArrayLike,
                              x0: npt.ArrayLike, iterations: int = 30,
                              tolerance: float = 1e-12) -> npt.NDArray[np.float64]:
    """Poses solving f(d, q, x) = 0 by Newton's method from ``x0`` (NaN rows if not)."""
    x = np.array(x0, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    active = np.ones(len(x), bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(iterations):
            if not active.any():
                break
            f = mech.constraints(d, q[active], x[active])
            jx = mech.jacobian_pose(d, q[active], x[active])
            try:
                dx = np.linalg.solve(jx, f[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                dx = np.linalg.lstsq(jx.reshape(-1, jx.shape[-1]), f.reshape(-1),
                                     rcond=None)[0][None] * np.nan
            x[active] -= dx
            size = np.linalg.norm(dx, axis=1)
            done = size <= tolerance * (1.0 + np.linalg.norm(x[active], axis=1))
            idx = np.flatnonzero(active)
            active[idx[done | ~np.isfinite(size)]] = False
        f = mech.constraints(d, q, x)
        scale = np.abs(mech.jacobian_pose(d, q, x)).max(axis=(1, 2))
        bad = ~(np.abs(f).max(axis=1) <= 1e-8 * (1.0 + scale * (1.0 + np.abs(x).max(axis=1))))
    x[bad] = np.nan
    return x


# --- Robust losses -----------------------------------------------------------------


def _weight(u: npt.NDArray[np.float64], loss: str) -> npt.NDArray[np.float64]:
    if loss == "huber":
        return np.minimum(1.0, HUBER_K / np.maximum(u, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / CAUCHY_C) ** 2)
    return np.ones_like(u)


def robust_scale(norms: npt.NDArray[np.float64], k: int) -> float:
    """σ from the per-pose standardised residual norms: their median over the
    median of the χ distribution with k degrees of freedom (a clean pose)."""
    return float(np.median(norms) / math.sqrt(chi2_quantile(0.5, k)))


def _pose_norms(r, cov):
    """Standardised residual norm of every pose: √(rᵢᵀ Cᵢ⁻¹ rᵢ), or ‖rᵢ‖ if whitened."""
    if cov is None:
        return np.sqrt(np.einsum("ni,ni->n", r, r))
    with np.errstate(invalid="ignore"):
        try:
            sol = np.linalg.solve(cov, r[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # a pose at a singularity: C is not invertible
            sol = np.einsum("nij,nj->ni", np.linalg.pinv(cov), r)
    return np.sqrt(np.einsum("ni,ni->n", r, sol))


# --- The solver --------------------------------------------------------------------


def _setup(m, formulation, q, x, sx, sq, assembly, free):
    """The model of one formulation, the free names, and the residuals per pose."""
    model = Model(m, formulation, q, x, np.ones(len(m.pose)) if sx is None else sx**2,
                  None if sq is None or not np.any(sq > 0) else sq**2, assembly)
    names = tuple(n for n, keep in zip(m.params, free, strict=True) if keep)
    k = len(m.pose) if formulation == "explicit" else len(m.constraint_names)
    return model, names, k


def _robust(norms, loss, loss_scale, k):
    """(scale, weights) of the robust loss from the standardised pose norms;
    (None, None) for least squares."""
    if loss == "linear":
        return None, None
    s = float(loss_scale) if loss_scale is not None else \
        max(robust_scale(norms, k), np.finfo(float).tiny)
    return s, _weight(norms / s, loss)


@dataclass(frozen=True)
class _Sums:
    """One pass over the poses at some parameters: JᵀWJ and JᵀWr over the free
    parameters (None when not asked for), Σ w‖r‖², Σ ‖r‖², the standardised norm of
    every pose (None when not asked for) and the rows that are not finite."""

    jtj: npt.NDArray[np.float64] | None
    jtr: npt.NDArray[np.float64] | None
    cost: float
    rr: float
    norms: npt.NDArray[np.float64] | None
    bad: npt.NDArray[np.bool_]


class _Chunks:
    """The passes of the general loop over the poses, chunk by chunk.

    Each pass evaluates the formulation's residuals r, Jacobian J and per-pose
    covariance C on ``chunk`` poses at a time and keeps only sums over the poses
    (and a number or two per pose), so that memory is bounded by the chunk, not
    by N.  With a single chunk the last evaluation is kept, so a pass repeated at
    the same parameters costs nothing.
    """

    def __init__(self, model: Model, free: npt.NDArray[np.bool_], chunk: int) -> None:
        n = len(model.q)
        self.n, self.free = n, free
        self.parts = [(a, Model(model.mech, model.formulation, model.q[a:a + chunk],
                                model.x[a:a + chunk], model.pose_var, model.joint_var,
                                model.assembly)) for a in range(0, n, chunk)]
        self._cache: tuple | None = None

    def _evaluate(self, part: Model, d, d_weights):
        if len(self.parts) > 1:
            return part.evaluate(d, d_weights)
        key = (d.tobytes(), None if d_weights is None else d_weights.tobytes())
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, part.evaluate(d, d_weights))
        return self._cache[1]

    def _weighted(self, r, jac, w, a, *, with_jacobian: bool = True):
        """√w r and √w J (free columns) of the chunk starting at pose a, flattened."""
        if w is None:
            rw = r.reshape(-1)
            return rw, jac[:, :, self.free].reshape(len(rw), -1) if with_jacobian else None
        sw = np.sqrt(w[a:a + len(r)])
        rw = (r * sw[:, None]).reshape(-1)
        if not with_jacobian:
            return rw, None
        return rw, (jac[:, :, self.free] * sw[:, None, None]).reshape(len(rw), -1)

    def sums(self, d, w=None, d_weights=None, *, normal: bool = True,
             norms: bool = False) -> _Sums:
        p = int(self.free.sum())
        jtj, jtr = (np.zeros((p, p)), np.zeros(p)) if normal else (None, None)
        cost = rr = 0.0
        out_norms = np.full(self.n, np.nan) if norms else None
        bad = np.zeros(self.n, bool)
        for a, part in self.parts:
            r, jac, cov = self._evaluate(part, d, d_weights)
            b = a + len(r)
            bad[a:b] = ~np.isfinite(r).all(axis=1) | ~np.isfinite(jac).all(axis=(1, 2))
            if norms:
                good = ~bad[a:b]
                out_norms[a:b][good] = _pose_norms(r[good], None if cov is None else cov[good])
            rw, jw = self._weighted(r, jac, w, a, with_jacobian=normal)
            with np.errstate(invalid="ignore", over="ignore"):
                cost += float(rw @ rw)
                rr += float(np.sum(r * r))
                if normal:
                    jtj += jw.T @ jw
                    jtr += jw.T @ rw
        return _Sums(jtj, jtr, cost, rr, out_norms, bad)

    def qr(self, d, w=None):
        """(R_J, R_r) of the QR factorisation of the weighted [J | r] at d."""
        upper = None
        for a, part in self.parts:
            r, jac, _ = self._evaluate(part, d, None)
            rw, jw = self._weighted(r, jac, w, a)
            upper = qr_reduce(upper, np.column_stack([jw, rw]))
        p = int(self.free.sum())
        return upper[:p, :p], upper[:p, p]

    def statistics(self, d, w=None):
        """R of the QR of √W J (its singular values are √W J's), the meat
        Σ Jᵢᵀ Wᵢ Cᵢ Wᵢ Jᵢ (C = I for whitened residuals), Σ ‖r‖² and the pose norms
        at d, in one pass (W = I when ``w`` is None)."""
        p = int(self.free.sum())
        upper, meat, rr = None, np.zeros((p, p)), 0.0
        norms = np.empty(self.n)
        for a, part in self.parts:
            r, jac, cov = self._evaluate(part, d, None)
            jf = jac[:, :, self.free]
            norms[a:a + len(r)] = _pose_norms(r, cov)
            rr += float(np.sum(r * r))
            if w is None:
                upper = qr_reduce(upper, jf.reshape(-1, p))
                meat += _meat(jf, cov)
            else:
                wa = w[a:a + len(r)]
                upper = qr_reduce(upper, (jf * np.sqrt(wa)[:, None, None]).reshape(-1, p))
                meat += _meat(jf * wa[:, None, None], cov)
        return upper, meat, rr, norms


def calibrate(
    mech: str | Mechanism,
    initial: Mapping[str, float] | npt.ArrayLike,
    joints: npt.ArrayLike,
    poses: npt.ArrayLike,
    *,
    max_iterations: int = MAX_ITERATIONS,
    step_tolerance: float = STEP_TOLERANCE,
    statistics: bool = True,
    formulation: str = DEFAULT_FORMULATION,
    loss: str = "linear",
    loss_scale: float | None = None,
    fix: Iterable[str] | str | None = None,
    pose_std: float | npt.ArrayLike | None = None,
    joint_std: npt.ArrayLike | Mapping[str, float] | None = None,
    assembly: object = None,
) -> CalibrationResult:
    """Calibrate from ``initial`` by Gauss-Newton (Levenberg-Marquardt when a step fails).

    Parameters
    ----------
    mech : mechanism name or object
    initial : starting values, array in PARAMS order or mapping by name
    joints : (N, len(JOINTS)) joint readings
    poses : (N, len(POSE)) measured poses
    formulation : ``"implicit"``, ``"weighted"`` (default) or ``"explicit"``
    loss : ``"linear"`` (least squares), ``"huber"`` or ``"cauchy"``
    loss_scale : the scale of the robust loss, in the units of the
        standardised residuals (mm, or multiples of ``pose_std`` when given);
        default: estimated robustly from the residuals at every iteration
    fix : parameter names held at their initial values (list or "a,b")
    pose_std : standard deviation of each pose coordinate (scalar or per
        coordinate).  Given, it is the noise the covariance is computed with;
        not given, the poses weigh alike and σ is estimated from the residuals.
    joint_std : standard deviation of each joint reading (per joint, array or
        mapping); it needs ``pose_std`` to weigh the two against each other
    assembly : the robot's assembly mode, for the closed-form forward
        kinematics of the explicit formulation; without it, the forward
        kinematics is solved by Newton's method from each measured pose
    statistics : compute the covariance, outliers and identifiability at the
        solution (default); False returns the parameters and history only

    Raises
    ------
    InputError : malformed input
    RankDeficientError : the data cannot tell some parameters apart (names them)
    DivergedError : no step, however damped, lowers the cost, or the residuals
        cannot be evaluated at the initial values
    """
    m = mechanism(mech)
    d = parameter_vector(m, initial)
    d0 = d.copy()
    q, x = check_rows(m, joints, poses)
    if max_iterations < 1:
        raise InputError(f"max_iterations must be at least 1, got {max_iterations}")
    if formulation not in FORMULATIONS:
        raise InputError(f"unknown formulation {formulation!r}; choose one of "
                         f"{', '.join(FORMULATIONS)}")
    if loss not in LOSSES:
        raise InputError(f"unknown loss {loss!r}; choose one of {', '.join(LOSSES)}")
    if loss_scale is not None and not (np.isfinite(loss_scale) and loss_scale > 0):
        raise InputError(f"loss_scale must be positive, got {loss_scale}")
    fixed = fixed_mask(m, fix)
    free = ~fixed
    sx = _std_vector(pose_std, m.pose, "pose_std")
    sq = _std_vector(joint_std, m.joints, "joint_std")
    if sq is not None and sx is None:
        raise InputError("joint_std needs pose_std too, to weigh joint noise against pose "
                         "noise")
    if sx is not None and np.any(sx <= 0) and (sq is None or not np.any(sq > 0)):
        raise InputError("pose_std must be positive when there is no joint noise")
    if formulation == "explicit" and len(m.constraint_names) != len(m.pose):
        raise InputError(f"the explicit formulation needs as many constraints as pose "
                         f"coordinates; mechanism {m.name} has {len(m.constraint_names)} "
                         f"and {len(m.pose)}")
    if FAST_SOLVER and formulation == "implicit" and loss == "linear" and not fixed.any() \
            and sx is None and sq is None:
        # normal equations accumulated in chunks of poses: the large-N path
        try:
            sol = gauss_newton(m, d, q, x, max_iterations=max_iterations,
                               step_tolerance=step_tolerance)
        except RankDeficientError as exc:
            raise _with_fix_hint(exc) from None
        except DivergedError:
            sol = None  # the general loop below falls back to Levenberg-Marquardt
        if sol is not None:
            history = tuple(Iteration(i, a, b) for i, (a, b) in enumerate(sol.history))
            if not statistics:
                return CalibrationResult(m, d0, sol.values, history, sol.converged,
                                         sol.stop_reason, sol.residual_norm, len(q),
                                         sol.singular_values, formulation, loss)
            model, names, k = _setup(m, formulation, q, x, sx, sq, assembly, free)
            return _statistics(m, _Chunks(model, free, CHUNK), formulation, loss, d0,
                               sol.values, history, sol.converged, sol.stop_reason, names, k,
                               sol.singular_values, False, loss_scale)

    model, names, k = _setup(m, formulation, q, x, sx, sq, assembly, free)
    chunks = _Chunks(model, free, CHUNK)
    robust = loss != "linear"
    cur = chunks.sums(d, normal=not robust, norms=robust)
    bad = cur.bad
    if formulation != "implicit":  # these divide by ∂f/∂pose
        singular = ~(pose_condition(m, d, q, x) >= SINGULAR_RCOND)
        if model.joint_var is not None and formulation == "weighted":
            singular &= bad  # joint noise keeps the covariance of such a pose regular
        if singular.any():
            raise SingularPoseError(
                [int(i) for i in np.flatnonzero(singular)],
                f"the measured pose is at a singularity of {m.name} (∂f/∂pose is singular "
                f"there, its reciprocal condition number below {SINGULAR_RCOND:g}), which "
                f"the {formulation} formulation divides by; remove these poses, or use the "
                "implicit formulation, which does not")
    if bad.any():
        rows = ", ".join(str(int(i)) for i in np.flatnonzero(bad)[:10])
        raise DivergedError(
            f"the {formulation} residuals cannot be evaluated at the initial values for "
            f"{int(bad.sum())} pose row(s) ({rows}): the forward kinematics in the robot's "
            "assembly mode has no solution there; start from values closer to the "
            "robot's geometry, or use the implicit formulation, which needs no forward "
            "kinematics")

    history: list[Iteration] = []
    converged = False
    reason = f"reached the maximum of {max_iterations} iterations"
    singular = np.array([])
    damping_hint = 0.0
    for it in range(max_iterations):
        s, w = _robust(cur.norms, loss, loss_scale, k)
        acc = chunks.sums(d, w) if robust else cur  # the normal equations at d
        cost, norm = acc.cost, math.sqrt(cur.rr)
        try:
            # the normal equations when well conditioned, else the SVD of the R of
            # a QR of the weighted J, which names what the data cannot separate
            step = normal_equations_step(acc.jtj, acc.jtr, names) or \
                least_squares_step(*chunks.qr(d, w), names)
        except RankDeficientError as exc:
            raise _with_fix_hint(exc) from None
        singular = step.singular_values
        dnorm = float(np.linalg.norm(d))
        method, lam = "gauss-newton", 0.0
        delta = step.delta
        while True:
            d_new = d.copy()
            d_new[free] += delta
            step_norm = float(np.linalg.norm(delta))
            small = step_norm <= step_tolerance * (step_tolerance + dnorm)
            # judge the step with this iteration's weights frozen: the step is a
            # descent direction for that cost, not for one whose weights move too
            trial = chunks.sums(d_new, w, d, normal=False)
            cost_new = trial.cost if not trial.bad.any() and math.isfinite(trial.cost) \
                else math.inf
            if math.isfinite(cost_new) and (cost_new <= cost * (1 + 1e-12) + 1e-300 or small):
                nxt = chunks.sums(d_new, normal=not robust, norms=robust)
                break
            lam = max(LM_START, damping_hint / LM_GROWTH) if lam == 0.0 else lam * LM_GROWTH
            if lam > LM_MAX:
                raise DivergedError(
                    f"iteration {it}: no step lowers the cost from {cost:.6g}, even damped "
                    f"to λ = {LM_MAX:g}; the initial values may be too far from the robot's "
                    "geometry, or the measurements do not fit this mechanism and its modes")
            method = "levenberg-marquardt"
            delta = _damped_step(step.scale, acc.jtj, acc.jtr, lam)
        damping_hint = lam
        history.append(Iteration(it, norm, step_norm, method, lam, s))
        d, cur = d_new, nxt
        if small:
            converged = True
            reason = f"step below tolerance ({step_norm:.2g} <= {step_tolerance:g}·‖d‖)"
            break
    if not statistics:
        return CalibrationResult(m, d0, d, tuple(history), converged, reason,
                                 math.sqrt(cur.rr), len(q), singular, formulation, loss,
                                 tuple(n for n, f in zip(m.params, free, strict=True) if not f))
    return _statistics(m, chunks, formulation, loss, d0, d, tuple(history), converged, reason,
                       names, k, singular, sx is not None, loss_scale)


def _damped_step(scale, jtj, jtr, lam):
    """Levenberg-Marquardt step (JsᵀJs + λI) z = −Jsᵀ r in column-scaled coordinates
    Js = J D⁻¹, D = diag(scale), from JᵀJ and Jᵀr."""
    a = jtj / np.outer(scale, scale) + lam * np.eye(len(scale))
    z = np.linalg.solve(a, -(jtr / scale))
    return z / scale


def _with_fix_hint(exc: RankDeficientError) -> RankDeficientError:
    combo = exc.combination
    if not combo:
        return exc
    first = next(iter(combo))
    hint = (f"; to calibrate the rest, hold {first} at its initial value with --fix {first} "
            f"(fix=[{first!r}] in Python)")
    return RankDeficientError(f"{exc}{hint}", combo)


def _meat(jw, cov):
    """Σᵢ Jᵢᵀ Cᵢ Jᵢ over the poses (Σᵢ Jᵢᵀ Jᵢ when C is None), as two plain products
    (a three-operand einsum here is ten times slower)."""
    flat = jw.reshape(-1, jw.shape[2])
    if cov is None:
        return flat.T @ flat
    return flat.T @ np.einsum("nij,njq->niq", cov, jw).reshape(-1, jw.shape[2])


def _statistics(m, chunks, formulation, loss, d0, d, history, converged, reason, names, k,
                singular, sigma_given, loss_scale):
    """The covariance of the estimate, outliers and identifiability at the solution,
    pass by pass over the poses (nothing of size (N, k, P) is held)."""
    if loss == "linear":  # one pass
        s, w = None, np.ones(chunks.n)
        upper, meat, rr, norms = chunks.statistics(d)
    else:  # the weights need every pose's norm first
        s, w = _robust(chunks.sums(d, normal=False, norms=True).norms, loss, loss_scale, k)
        upper, meat, rr, norms = chunks.statistics(d, w)
    free, n_poses = chunks.free, chunks.n
    ident = identifiability_from_r(upper, n_poses * k, names)
    dof = max(n_poses * k - int(free.sum()), 1)
    if loss == "linear":
        variance = float(np.sum(norms**2) / dof)
    elif loss_scale is not None:
        variance = float(loss_scale) ** 2
    else:
        variance = s**2
    sigma2 = 1.0 if sigma_given else variance
    # sandwich: B⁻¹ (Jᵀ W C W J) B⁻¹ σ², B = Jᵀ W J; C = I for whitened residuals
    bread_inv = _inverse_via_svd(ident)
    c_free = bread_inv @ meat @ bread_inv * sigma2
    covariance = np.zeros((len(d), len(d)))
    covariance[np.ix_(free, free)] = 0.5 * (c_free + c_free.T)
    sigma = math.sqrt(sigma2) if not sigma_given else 1.0
    cutoff = math.sqrt(chi2_quantile(1.0 - OUTLIER_FALSE_ALARM / max(n_poses, 1), k))
    ref = s if s is not None else math.sqrt(variance)
    outliers = np.flatnonzero(norms > cutoff * ref).astype(np.int64)
    fixed = tuple(n for n, f in zip(m.params, free, strict=True) if not f)
    return CalibrationResult(
        m, d0, d, history, converged, reason, math.sqrt(rr), n_poses, singular,
        formulation, loss, fixed, covariance, sigma if sigma_given else math.sqrt(variance),
        sigma_given, variance, outliers, w, ident)


def _inverse_via_svd(ident: Identifiability) -> npt.NDArray[np.float64]:
    """(JᵀWJ)⁻¹ from the column-scaled SVD of √W J."""
    if ident.rank < len(ident.names):
        raise CalibrationError("the identification Jacobian lost rank at the solution")
    v = ident.vt.T / ident.singular_values
    return (v @ v.T) / np.outer(ident.scale, ident.scale)


# --- Applying the result -------------------------------------------------------------


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise InputError(f"cannot write {value!r} to a robot file")


def calibrated_robot_toml(robot, result: CalibrationResult) -> str:
    """A robot file whose ``[nominal]`` values are the calibrated ones.

    Every other section of the robot's file is kept as it was; a comment
    block records where the values came from and their standard errors.
    """
    mech = result.mechanism
    if robot.mechanism.name != mech.name:
        raise InputError(f"the result is for mechanism {mech.name}, the robot is "
                         f"{robot.mechanism.name}")
    data = dict(robot.raw)
    lines = [f"# Calibrated by pmcalib from {robot.source}: {result.n_poses} poses, "
             f"{result.formulation} formulation, {result.loss} loss"
             + (f", fixed {', '.join(result.fixed)}" if result.fixed else "") + ".",
             "# [nominal] holds the calibrated values (standard errors in the comments)."]
    for key, value in data.items():
        if not isinstance(value, dict) and key != "nominal":
            lines.append(f"{key} = {_toml_value(value)}")
    se = result.std_errors
    lines += ["", "[nominal]"]
    for name, v, s in zip(mech.params, result.values, se, strict=True):
        note = "held fixed" if name in result.fixed else f"± {s:.3g} {mech.units[name]}"
        lines.append(f"{name} = {float(v)!r}  # {note}")
    for key, value in data.items():
        if key == "nominal" or not isinstance(value, dict):
            continue
        lines += ["", f"[{key}]"]
        nested = []
        for k, v in value.items():
            if isinstance(v, dict):
                nested.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in nested:
            lines += ["", f"[{key}.{k}]"] + [f"{a} = {_toml_value(b)}" for a, b in v.items()]
    return "\n".join(lines) + "\n"


def write_robot(robot, result: CalibrationResult, path) -> None:
    """Write calibrated_robot_toml() to ``path`` atomically, never over the input file."""
    import os
    import tempfile
    from pathlib import Path

    out = Path(path)
    src = Path(robot.source)
    if not robot.source.startswith("<") and src.exists() and out.exists() \
            and out.resolve() == src.resolve():
        raise InputError(f"{out}: will not write the calibrated robot over the robot file it "
                         "came from; choose another name")
    text = calibrated_robot_toml(robot, result)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise
