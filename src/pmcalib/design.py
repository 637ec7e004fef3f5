"""Optimal calibration poses: D-optimal (Fedorov exchange) and G-optimal (minimax) selection.

Among candidate poses (the usable points of a fine workspace grid), choose K
that maximise det(Σᵢ Jᵢᵀ Jᵢ), the information of the chosen formulation's
identification Jacobian at the nominal parameters: the smallest confidence
ellipsoid of the parameters for the budget.  Each pose contributes a block
Jᵢ (k, P); adding or removing it changes the determinant by the factor
det(I ± Jᵢ M⁻¹ Jᵢᵀ), so a greedy start and the exchange passes need only
small k × k determinants over all candidates at once.

G-optimal (minimax) selection minimises instead the worst predicted position
variance over a workspace sample, which may reach beyond the candidates (the
usable workspace, of which the candidates are the part the real robot surely
reaches): an approximate design by a saddle-point multiplicative algorithm,
with a certified lower bound on what any design from the candidates can do,
then an exchange on the linear criterion that the saddle point's worst-case
weights define.  Nothing here knows any mechanism.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pmcalib.errors import InputError
from pmcalib.options import DEFAULT_FORMULATION, FORMULATIONS, NoiseModel, fixed_mask
from pmcalib.residuals import whitened_jacobian
from pmcalib.robot import Robot
from pmcalib.selection import grid, reachable, singularity_margin
from pmcalib.stats import explicit_jacobians, position_std, symmetric_inverse

Array = npt.NDArray[np.float64]

#: Fine grid step (as a share of the mean mm workspace range) for candidate poses:
#: 0.5 mm on a 200 mm workspace.  A fine grid lets the distinct chosen poses
#: cluster tightly around the few best places, as an optimal design wants.
CANDIDATE_STEP = 0.0025
STRATEGIES = ("uniform", "d-optimal", "g-optimal")
#: Most grid points to consider for candidates (the grid is coarsened beyond it).
MAX_CANDIDATES = 200_000
#: How far the real robot's parameters may be from the nominal ones, for the
#: candidates' sake: lengths in the mechanism's length unit, angles in radians.
PARAMETER_TOLERANCE = {"length": 1.0, "rad": 0.02}
#: Smallest singularity margin of a usable pose (pmcalib.selection.singularity_margin).
MIN_MARGIN = 0.05


@dataclass(frozen=True)
class Candidates:
    """Usable poses: workspace grid points, their joints, and margins."""

    poses: Array
    joints: Array
    margin: Array

    def __len__(self) -> int:
        return len(self.poses)


def candidates(robot: Robot, step: float | None = None, margin: float = MIN_MARGIN,
               params: npt.ArrayLike | None = None,
               tolerance: float | dict[str, float] | None = None) -> Candidates:
    """The usable points of a workspace grid that the real robot will reach too.

    Usable: reachable by the inverse kinematics within the joint limits, the
    forward kinematics gives the pose back, and the singularity margin exceeds
    ``margin``.  An optimal design goes to the edges of that region, where the
    real robot, a little different from the nominal one, may not assemble at
    the commanded joints; so a candidate is kept only if the forward kinematics
    at its joints still exists with the parameters at every corner of the box
    nominal ± ``tolerance`` (default PARAMETER_TOLERANCE: 1 length unit,
    0.02 rad).
    """
    mech = robot.mechanism
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    if step is None:
        step = grid_step(robot, CANDIDATE_STEP)
    x = grid(robot, step)
    q, ok = reachable(robot, x, p)
    x, q = x[ok], q[ok]
    m = singularity_margin(robot, q, x, p)
    keep = m > margin
    x, q, m = x[keep], q[keep], m[keep]
    tol = parameter_tolerance(robot, tolerance)
    if np.any(tol > 0) and len(x) and mech.has_forward_kinematics:
        keep = np.ones(len(x), bool)
        with np.errstate(invalid="ignore"):
            for corner in tolerance_corners(len(p)):
                xf = mech.forward_kinematics(p + corner * tol, q, robot.assembly_arg)
                keep &= np.isfinite(xf).all(axis=1)
        x, q, m = x[keep], q[keep], m[keep]
    return Candidates(x, q, m)


def tolerance_corners(n: int, limit: int = 512) -> Array:
    """Sign vectors of the corners of an n-dimensional box (all, or ``limit`` of them)."""
    if 2**n <= limit:
        return np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    rng = np.random.default_rng(0)
    return rng.choice([-1.0, 1.0], size=(limit, n))


def grid_step(robot: Robot, share: float, max_points: int | None = None) -> float:
    """A grid step (mm) of ``share`` of the mean mm workspace range, coarsened so that
    the grid (pmcalib.selection.grid, which divides angles as finely) has at most
    ``max_points`` (default MAX_CANDIDATES) points."""
    mech = robot.mechanism
    ranges = robot.workspace[:, 1] - robot.workspace[:, 0]
    mm = mech.length_mask(mech.pose)
    reference = float(np.mean(ranges[mm])) if mm.any() else 1.0
    cap = MAX_CANDIDATES if max_points is None else max_points
    return max(share * reference, reference / cap ** (1.0 / len(ranges)))


def parameter_tolerance(robot: Robot, tolerance: float | dict[str, float] | None = None,
                        ) -> Array:
    """Per-parameter uncertainty of the nominal values that candidates must tolerate."""
    mech = robot.mechanism
    if isinstance(tolerance, dict):
        for n in tolerance:
            if n not in mech.params:
                raise InputError(f"tolerance: mechanism {mech.name} has no parameter {n!r}")
        return np.array([float(tolerance.get(n, 0.0)) for n in mech.params])
    if tolerance is not None:
        return np.full(len(mech.params), float(tolerance))
    return np.array([PARAMETER_TOLERANCE["rad" if n in mech.angles else "length"]
                     for n in mech.params])


def tolerance_pair(robot: Robot, tolerance: dict[str, float] | None = None,
                   ) -> tuple[float, float]:
    """(length, angle) of the reachability guard: the largest tolerance of each kind
    (PARAMETER_TOLERANCE when ``tolerance`` is None)."""
    tol = parameter_tolerance(robot, tolerance)
    rad = robot.mechanism.angle_mask(robot.mechanism.params)
    return float(tol[~rad].max(initial=0.0)), float(tol[rad].max(initial=0.0))


def guard_text(robot: Robot, tolerance: dict[str, float] | None = None) -> str:
    """The reachability guard in words, for files and reports."""
    length, angle = tolerance_pair(robot, tolerance)
    if length == 0 and angle == 0:
        return "no reachability guard"
    return (f"reachable even with every parameter off by up to {length:g} mm / {angle:g} rad "
            "from nominal")


def information_blocks(robot: Robot, joints: npt.ArrayLike, poses: npt.ArrayLike, *,
                       formulation: str = DEFAULT_FORMULATION,
                       params: npt.ArrayLike | None = None,
                       pose_std: float | npt.ArrayLike = 1.0,
                       joint_std: npt.ArrayLike | None = None,
                       fix: Iterable[str] | str | None = None) -> Array:
    """(N, k, P_free) whitened identification Jacobian of every candidate pose."""
    if formulation not in FORMULATIONS:
        raise InputError(f"unknown formulation {formulation!r}; choose one of "
                         f"{', '.join(FORMULATIONS)}")
    mech = robot.mechanism
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    sx = np.broadcast_to(np.asarray(pose_std, dtype=np.float64), (len(mech.pose),))
    sq = None if joint_std is None or not np.any(np.asarray(joint_std) > 0) \
        else np.asarray(joint_std, dtype=np.float64) ** 2
    jac = whitened_jacobian(mech, formulation, np.asarray(joints, dtype=np.float64),
                            np.asarray(poses, dtype=np.float64), p,
                            NoiseModel(sx**2, sq, True, 1.0), robot.assembly_arg)
    return jac[:, :, ~fixed_mask(mech, fix)]


def _block_products(a: Array, b: Array) -> Array:
    """(n, k, k) products a[i] b[i]ᵀ of (n, k, P) stacks of small blocks.

    One row-wise dot product per entry: for k of 1–3 that is several times faster
    than np.matmul over n tiny matrices."""
    n, k, _ = a.shape
    out = np.empty((n, k, k))
    for r in range(k):
        for c in range(k):
            out[:, r, c] = np.einsum("np,np->n", a[:, r], b[:, c])
    return out


def _gain(blocks: Array, minv: Array) -> Array:
    """det(I + Jᵢ M⁻¹ Jᵢᵀ) for every block Jᵢ (k, P), through one matrix product."""
    n, k, p = blocks.shape
    w, v = np.linalg.eigh(minv)
    root = v * np.sqrt(np.clip(w, 0, None))  # M⁻¹ = root rootᵀ
    y = (blocks.reshape(n * k, p) @ root).reshape(n, k, p)
    if k == 1:
        return 1.0 + np.einsum("nip,nip->n", y, y)
    s = _block_products(y, y)
    if k == 2:
        return (1 + s[:, 0, 0]) * (1 + s[:, 1, 1]) - s[:, 0, 1] * s[:, 1, 0]
    return np.linalg.det(np.eye(k) + s)


def d_optimal(blocks: npt.ArrayLike, budget: int, *, distinct: bool = True,
              max_passes: int = 50) -> npt.NDArray[np.int64]:
    """Indices of ``budget`` candidates maximising det(Σ Jᵢᵀ Jᵢ) (sorted).

    A greedy sequential start, then Fedorov exchange passes: each chosen pose
    in turn is swapped for the candidate that raises the determinant most,
    until a pass changes nothing.  With ``distinct`` every candidate is used
    at most once; otherwise a pose may be measured repeatedly (the index
    repeats).
    """
    j = np.asarray(blocks, dtype=np.float64)
    n, k, p = j.shape
    if budget < 1 or (distinct and budget > n):
        raise InputError(f"budget must be between 1 and the {n} usable candidate poses, "
                         f"got {budget}")
    if budget * k < p:
        raise InputError(f"a budget of {budget} poses gives {budget * k} equations, "
                         f"fewer than the {p} parameters")
    info_all = np.einsum("nip,niq->pq", j, j)
    ridge = 1e-8 * np.trace(info_all) / n / p * np.eye(p)
    count = np.zeros(n, np.int64)
    info = ridge.copy()
    for _ in range(budget):
        g = _gain(j, symmetric_inverse(info))
        if distinct:
            g[count > 0] = -np.inf
        best = int(np.argmax(g))
        count[best] += 1
        info += j[best].T @ j[best]
    info -= ridge
    for _ in range(max_passes):
        info, swapped = _exchange_pass(j, info, count, ridge, lambda minv: _gain(j, minv),
                                       distinct)
        if not swapped:
            break
    return np.repeat(np.arange(n), count)


def _exchange_pass(j: Array, info: Array, count: npt.NDArray[np.int64], ridge: Array,
                   gain_of, distinct: bool) -> tuple[Array, bool]:
    """One pass of Fedorov exchanges: each chosen pose in turn, swapped for the
    candidate whose ``gain_of(inverse information without it)`` is largest, if
    that beats keeping it.  ``count`` is updated in place."""
    swapped = False
    for i in np.repeat(np.arange(len(count)), count):
        reduced = info - j[i].T @ j[i]
        gain = gain_of(symmetric_inverse(reduced + ridge))
        current = gain[i]
        if distinct:
            gain[count > 0] = -np.inf
        c = int(np.argmax(gain))
        if gain[c] > current * (1 + 1e-9):
            count[i] -= 1
            count[c] += 1
            info = reduced + j[c].T @ j[c]
            swapped = True
    return info, swapped


def position_jacobians(robot: Robot, joints: npt.ArrayLike, poses: npt.ArrayLike,
                       params: npt.ArrayLike | None = None,
                       fix: Iterable[str] | str | None = None) -> Array:
    """(M, r, P_free) ∂x̂/∂params over the position (non-angle) coordinates: the
    predicted position variance at a pose is σ² tr(Gᵢ M⁻¹ Gᵢᵀ) (stats.position_std)."""
    mech = robot.mechanism
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    gp, _ = explicit_jacobians(mech, p, np.asarray(joints, dtype=np.float64),
                               np.asarray(poses, dtype=np.float64))
    lengths = [i for i, n in enumerate(mech.pose) if n not in mech.angles]
    return gp[:, lengths, :][:, :, ~fixed_mask(mech, fix)]


def _variances(rows: Array, r: int, minv: Array) -> Array:
    """tr(Gᵢ M⁻¹ Gᵢᵀ) for blocks Gᵢ given as stacked rows (n·r, P)."""
    w, v = np.linalg.eigh(0.5 * (minv + minv.T))
    y = rows @ (v * np.sqrt(np.clip(w, 0, None)))
    return (y * y).reshape(-1, r * y.shape[1]).sum(axis=1)


@dataclass(frozen=True)
class MinimaxDesign:
    """An approximate (weighted) G-optimal design and the bounds it certifies.

    ``upper`` is max over the workspace of tr(Gᵢ M(ξ)⁻¹ Gᵢᵀ) for the weights
    ``weights`` (sum 1); ``lower`` is a lower bound on that worst case for
    every weighting of the candidates, hence for every design of K poses,
    whose worst predicted position standard error is at least σ √(lower/K).
    ``focus`` are the workspace weights of the saddle point (the worst places).
    """

    weights: Array
    focus: Array
    upper: float
    lower: float


def minimax_design(blocks: npt.ArrayLike, targets: npt.ArrayLike, *, iterations: int = 1500,
                   ) -> MinimaxDesign:
    """Weights ξ on candidates minimising maxₜ tr(Gₜ M(ξ)⁻¹ Gₜᵀ), M(ξ) = Σ ξᵢ Jᵢᵀ Jᵢ.

    The minimax problem is min over ξ of max over workspace weights μ of
    tr(A_μ M(ξ)⁻¹), A_μ = Σ μₜ Gₜᵀ Gₜ.  Each iteration puts μ on the currently
    worst targets (a soft maximum) and takes a multiplicative step of ξ toward
    the design that is optimal for that linear criterion (ξᵢ ← ξᵢ (dᵢ/φ)^½,
    dᵢ = tr(Jᵢ M⁻¹ A M⁻¹ Jᵢᵀ), φ = tr(A M⁻¹)).  For every μ and ξ,
    φ(ξ)² / maxᵢ dᵢ(ξ) is below the best linear value for μ (convexity of M⁻¹
    and scaling), hence below the minimax value: the lower bound.  The start
    is the D-optimal approximate design.
    """
    j = np.asarray(blocks, dtype=np.float64)
    g = np.asarray(targets, dtype=np.float64)
    n, k, p = j.shape
    # Everything the iterations need is linear in each pose's Gram matrix JᵢᵀJᵢ
    # (M(ξ) = Σ ξᵢ JᵢᵀJᵢ, tr(Jᵢ B Jᵢᵀ) = ⟨JᵢᵀJᵢ, B⟩), so they are formed once,
    # flattened, and each iteration is a few matrix-vector products.
    gram_j = np.einsum("nkp,nkq->npq", j, j).reshape(n, p * p)
    gram_g = np.einsum("nrp,nrq->npq", g, g).reshape(len(g), p * p)
    xi = np.full(n, 1.0 / n)

    def info(weights: Array) -> Array:
        return (weights @ gram_j).reshape(p, p)

    for _ in range(100):  # D-optimal start (multiplicative algorithm)
        d = gram_j @ symmetric_inverse(info(xi)).reshape(-1)
        xi *= d / p
        xi /= xi.sum()
    best, best_xi, best_mu, lower = np.inf, xi, None, 0.0
    for it in range(iterations):
        minv = symmetric_inverse(info(xi))
        f = gram_g @ minv.reshape(-1)
        worst = float(f.max())
        temp = 0.05 * 0.02 ** (it / max(iterations - 1, 1)) * worst  # annealed soft maximum
        mu = np.exp((f - worst) / temp)
        mu /= mu.sum()
        if worst < best:
            best, best_xi, best_mu = worst, xi.copy(), mu
        a = (mu @ gram_g).reshape(p, p)
        b = minv @ a @ minv
        d = gram_j @ b.reshape(-1)
        phi = float(np.sum(a * minv))
        lower = max(lower, phi**2 / float(d.max()))
        xi = xi * np.sqrt(np.clip(d, 0, None) / phi)
        xi /= xi.sum()
    return MinimaxDesign(best_xi, best_mu, best, lower)


def _linear_gain(blocks: Array, minv: Array, b: Array, sign: float = 1.0) -> Array:
    """tr((I ± Jᵢ M⁻¹ Jᵢᵀ)⁻¹ Jᵢ B Jᵢᵀ): how much adding (+) or removing (−) block Jᵢ
    lowers (+) or raises (−) tr(A M⁻¹), with B = M⁻¹ A M⁻¹ (Woodbury)."""
    n, k, p = blocks.shape
    flat = blocks.reshape(n * k, p)
    s = _block_products((flat @ minv).reshape(n, k, p), blocks)
    t = _block_products((flat @ b).reshape(n, k, p), blocks)
    if k == 1:
        return t[:, 0, 0] / (1 + sign * s[:, 0, 0])
    if k == 2:  # (I ± S)⁻¹ in closed form
        a, d, c = 1 + sign * s[:, 0, 0], 1 + sign * s[:, 1, 1], sign * s[:, 0, 1]
        return (d * t[:, 0, 0] + a * t[:, 1, 1] - 2 * c * t[:, 0, 1]) / (a * d - c * c)
    return np.einsum("nij,nji->n", np.linalg.inv(np.eye(k) + sign * s), t)


def g_optimal(blocks: npt.ArrayLike, targets: npt.ArrayLike, budget: int, *,
              distinct: bool = True, max_passes: int = 20, rounds: int = 3,
              iterations: int = 1500,
              start: npt.ArrayLike | None = None) -> tuple[npt.NDArray[np.int64], MinimaxDesign]:
    """Indices of ``budget`` candidates minimising the worst tr(Gₜ M⁻¹ Gₜᵀ) over targets.

    minimax_design() gives the approximate optimum, its bound and the worst-case
    weights μ of the workspace; exchange passes (as in d_optimal) then lower
    the linear criterion tr(A_μ M⁻¹) of an exact design of ``budget`` poses,
    starting from ``start`` (default: the D-optimal design).  Each round
    re-weighs μ toward the exact design's own worst targets; the design with
    the smallest actual worst case goes on to exchange passes judged by the
    worst variance itself (_minimax_exchange) and is returned, with the
    MinimaxDesign.  Targets may lie beyond the candidates (the usable
    workspace around the guarded candidates); with the candidates as targets
    the result is close to the D-optimal design (Kiefer–Wolfowitz).
    """
    j = np.asarray(blocks, dtype=np.float64)
    g = np.asarray(targets, dtype=np.float64)
    n, k, p = j.shape
    r = g.shape[1]
    gr = g.reshape(-1, p)
    approx = minimax_design(j, g, iterations=iterations)
    idx = d_optimal(j, budget, distinct=distinct) if start is None \
        else np.asarray(start, dtype=np.int64)
    count = np.bincount(idx, minlength=n)

    def worst_of(c: Array) -> tuple[float, Array]:
        m = np.einsum("n,nip,niq->pq", c.astype(float), j, j)
        f = _variances(gr, r, symmetric_inverse(m))
        return float(f.max()), f

    best_value, f = worst_of(count)
    best_count = count.copy()
    mu = approx.focus
    ridge = 1e-10 * np.trace(np.einsum("nip,niq->pq", j, j)) / n / p * np.eye(p)
    for _ in range(rounds):
        a = gr.T @ (gr * np.repeat(mu, r)[:, None])
        info = np.einsum("n,nip,niq->pq", count.astype(float), j, j)
        for _ in range(max_passes):
            info, swapped = _exchange_pass(
                j, info, count, ridge,
                lambda minv, a=a: _linear_gain(j, minv, minv @ a @ minv), distinct)
            if not swapped:
                break
        value, f = worst_of(count)
        if value < best_value:
            best_value, best_count = value, count.copy()
        # re-weigh toward this design's worst targets
        soft = np.exp((f - f.max()) / (0.005 * f.max()))
        mu = 0.5 * mu + 0.5 * soft / soft.sum()
    best_count = _minimax_exchange(j, g, best_count, distinct, max_passes)
    return np.repeat(np.arange(n), best_count), approx


def _minimax_exchange(j: Array, g: Array, count: npt.NDArray[np.int64], distinct: bool,
                      max_passes: int, shortlist: int = 12, active: int = 400,
                      ) -> npt.NDArray[np.int64]:
    """Exchange passes judged by the worst target variance itself.

    Each chosen pose in turn is swapped for the best of a shortlist (the
    candidates that most lower the linear criterion of the currently worst
    ``active`` targets) if that lowers the worst variance over those targets;
    a pass ends by checking the worst case over all targets, and the passes
    stop when it no longer falls.
    """
    n, k, p = j.shape
    r = g.shape[1]
    gr = g.reshape(-1, p)
    count = count.copy()
    ridge = 1e-10 * np.trace(np.einsum("nip,niq->pq", j, j)) / n / p * np.eye(p)

    def info_of(c: Array) -> Array:
        return np.einsum("n,nip,niq->pq", c.astype(float), j, j)

    info = info_of(count)
    f = _variances(gr, r, symmetric_inverse(info))
    worst, best = float(f.max()), count.copy()
    for _ in range(max_passes):
        act = np.argsort(f)[-active:]
        rows = g[act].reshape(-1, p)
        soft = np.exp((f[act] - f[act].max()) / (0.01 * f[act].max()))
        a = rows.T @ (rows * np.repeat(soft / soft.sum(), r)[:, None])
        for i in np.flatnonzero(count):
            reduced = info - j[i].T @ j[i]
            rinv = symmetric_inverse(reduced + ridge)
            gain = _linear_gain(j, rinv, rinv @ a @ rinv)
            if distinct:
                gain[count > 0] = -np.inf
            gain[i] = np.inf  # the pose itself is always on the shortlist
            short = np.argpartition(-gain, min(shortlist, n - 1))[: shortlist + 1]
            short = short[gain[short] > -np.inf]  # chosen poses are not candidates
            values = [float(_variances(rows, r, symmetric_inverse(reduced + j[c].T @ j[c]
                                                                  + ridge)).max())
                      for c in short]
            c = int(short[int(np.argmin(values))])
            here = values[int(np.flatnonzero(short == i)[0])]
            if c != i and min(values) < here * (1 - 1e-9):
                count[i] -= 1
                count[c] += 1
                info = reduced + j[c].T @ j[c]
        f = _variances(gr, r, symmetric_inverse(info))
        if float(f.max()) >= worst * (1 - 1e-6):
            break
        worst, best = float(f.max()), count.copy()
    return best


def uniform(robot: Robot, budget: int, margin: float = 0.0) -> tuple[Array, Array, float]:
    """The seed's grid: the largest number of usable grid points not above ``budget``.

    Returns joints, poses and the grid step; the step is found by bisection.
    """
    span = grid_step(robot, 1.0)

    def usable(step: float):
        x = grid(robot, step)
        q, ok = reachable(robot, x)
        x, q = x[ok], q[ok]
        if margin > 0 and len(q):
            keep = singularity_margin(robot, q, x) > margin
            x, q = x[keep], q[keep]
        return q, x

    lo, hi = span / 1000, span  # many points at lo, few at hi
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        if len(usable(mid)[0]) > budget:
            lo = mid
        else:
            hi = mid
    q, x = usable(hi)
    return q, x, float(hi)


def uniform_guarded(robot: Robot, budget: int, margin: float = MIN_MARGIN,
                    tolerance: float | dict[str, float] | None = None,
                    lattice: float = 0.01) -> Candidates:
    """The seed's grid rule on the candidates' region: of the grids ``lo:h:hi`` with
    h on a ``lattice`` (mm), the one with the most points that pass candidates()
    (usable and guarded against parameter error) not over ``budget``.

    The same grid rule as pmcalib.selection.select_uniform, with the same reach
    requirement as the optimal designs, so that all compare on one region.
    """
    cache: dict[int, Candidates] = {}

    def on(k: int) -> Candidates:
        if k not in cache:
            cache[k] = candidates(robot, round(k * lattice, 6), margin, tolerance=tolerance)
        return cache[k]

    extent = float(np.max(robot.workspace[:, 1] - robot.workspace[:, 0]))
    lo, hi = 1, max(2, int(extent / lattice))
    if len(on(hi)) > budget:
        raise InputError(f"no grid step gives at most {budget} usable poses")
    lo = max(1, int(grid_step(robot, CANDIDATE_STEP) / lattice))
    while len(on(lo)) <= budget and lo > 1:
        lo = max(1, lo // 2)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if len(on(mid)) > budget:
            lo = mid
        else:
            hi = mid
    best = on(hi)
    for kk in np.unique(np.round(np.linspace(hi, hi * 1.05 + 8, 25)).astype(int)):
        c = on(int(kk))
        if budget >= len(c) > len(best):
            best = c
    return best


@dataclass(frozen=True)
class DesignReport:
    """Predicted accuracy of a set of calibration poses (at unit-free σ scaling)."""

    joints: Array
    poses: Array
    parameter_std: Array  # (P,) predicted standard error of each parameter
    position_std: Array  # (M,) over the evaluation workspace

    @property
    def worst_position_std(self) -> float:
        return float(np.max(self.position_std))

    @property
    def mean_position_std(self) -> float:
        return float(np.sqrt(np.mean(self.position_std**2)))


def predict(robot: Robot, joints: npt.ArrayLike, poses: npt.ArrayLike,
            workspace: Candidates, *, formulation: str = DEFAULT_FORMULATION,
            pose_std: float = 1.0, joint_std: npt.ArrayLike | None = None,
            fix: Iterable[str] | str | None = None) -> DesignReport:
    """Predicted parameter and end-effector position standard errors of a pose set.

    The parameter covariance is σ² (Σ Jᵢᵀ Jᵢ)⁻¹ of the formulation's whitened
    Jacobian at the nominal parameters (exact for weighted and explicit); the
    position standard error is evaluated at every ``workspace`` pose.
    """
    mech = robot.mechanism
    free = ~fixed_mask(mech, fix)
    blocks = information_blocks(robot, joints, poses, formulation=formulation,
                                pose_std=pose_std, joint_std=joint_std, fix=fix)
    cov = np.zeros((len(mech.params),) * 2)
    cov[np.ix_(free, free)] = symmetric_inverse(np.einsum("nip,niq->pq", blocks, blocks))
    pos = position_std(mech, robot.nominal, cov, workspace.joints, workspace.poses)
    return DesignReport(np.asarray(joints), np.asarray(poses), np.sqrt(np.diag(cov)), pos)


def workspace(robot: Robot, step: float | None = None, margin: float = MIN_MARGIN) -> Candidates:
    """The usable workspace at the nominal parameters (no guard): where the robot is
    used, and where g-optimal designs judge the worst case.  Default step: 0.5% of
    the mean mm workspace range (1 mm on a 200 mm workspace)."""
    if step is None:
        step = grid_step(robot, 2 * CANDIDATE_STEP, MAX_CANDIDATES // 4)
    return candidates(robot, step, margin, tolerance=0.0)


def select(robot: Robot, budget: int, strategy: str = "d-optimal", *,
           formulation: str = DEFAULT_FORMULATION, distinct: bool = True,
           step: float | None = None, margin: float = MIN_MARGIN,
           joint_std: npt.ArrayLike | None = None,
           fix: Iterable[str] | str | None = None,
           tolerance: float | dict[str, float] | None = None,
           targets: Candidates | None = None,
           pool: Candidates | None = None) -> tuple[Array, Array]:
    """Joints and poses of ``budget`` calibration poses by ``strategy``.

    ``uniform`` is the seed's grid (pmcalib.selection.select_uniform: the finest
    with at most ``budget`` usable points); ``d-optimal`` picks from the usable
    points of a fine grid (``step``, default grid_step()) that the real
    robot reaches even if its parameters are ``tolerance`` off (see
    candidates(); 0 turns the guard off), to maximise det(JᵀJ) of
    ``formulation`` at the nominal parameters; ``g-optimal`` picks from the
    same candidates to minimise the worst predicted position variance over
    ``targets`` (default workspace(): the usable workspace, guard or not).
    ``pool``: the candidates, if the caller has them already (candidates() with
    the same step, margin and tolerance).
    """
    if strategy not in STRATEGIES:
        raise InputError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
    if strategy == "uniform":
        from pmcalib.selection import select_uniform

        sel = select_uniform(robot, budget=budget, min_margin=margin)
        return sel.joints, sel.poses
    cand = candidates(robot, step, margin, tolerance=tolerance) if pool is None else pool
    sx = max(robot.noise_std, 1e-12) if joint_std is not None else 1.0
    blocks = information_blocks(robot, cand.joints, cand.poses, formulation=formulation,
                                pose_std=sx, joint_std=joint_std, fix=fix)
    if strategy == "d-optimal":
        idx = d_optimal(blocks, budget, distinct=distinct)
    else:
        ws = workspace(robot, margin=margin) if targets is None else targets
        g = position_jacobians(robot, ws.joints, ws.poses, fix=fix) / sx
        idx, _ = g_optimal(blocks, g, budget, distinct=distinct)
    return cand.joints[idx], cand.poses[idx]


def position_map(robot: Robot, covariance: npt.ArrayLike, step: float | None = None,
                 params: npt.ArrayLike | None = None,
                 margin: float = MIN_MARGIN) -> tuple[Array, Array]:
    """Predicted end-effector position standard error over the workspace.

    Returns the workspace grid poses (M, n) and the standard error at each
    (NaN where the pose is not usable: unreachable, or within ``margin`` of a
    singularity, where it grows without bound), from the parameter covariance
    of a calibration (CalibrationResult.covariance).
    """
    if step is None:
        step = grid_step(robot, 0.01, MAX_CANDIDATES // 4)
    p = robot.nominal if params is None else np.asarray(params, dtype=np.float64)
    x = grid(robot, step)
    q, ok = reachable(robot, x, p)
    if ok.any():
        ok[ok] = singularity_margin(robot, q[ok], x[ok], p) > margin
    out = np.full(len(x), np.nan)
    if ok.any():
        out[ok] = position_std(robot.mechanism, p, covariance, q[ok], x[ok])
    return x, out


def figure_position_map(robot: Robot, covariance: npt.ArrayLike, path=None,
                        poses: npt.ArrayLike | None = None, step: float | None = None,
                        title: str | None = None) -> bytes:
    """Draw position_map() as a colour map (matplotlib Agg), with the calibration poses.

    Returns the PNG; with ``path`` it is also written there (atomically).
    """
    import io as _io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(robot.mechanism.pose) != 2:
        raise InputError("the position map is drawn for planar mechanisms only")
    x, sd = position_map(robot, covariance, step)
    xs, ys = np.unique(x[:, 0]), np.unique(x[:, 1])
    img = sd.reshape(len(xs), len(ys)).T
    fig, ax = plt.subplots(figsize=(6, 5))
    mesh = ax.pcolormesh(xs, ys, img, shading="nearest", cmap="viridis")
    unit = robot.mechanism.units.get(robot.mechanism.pose[0], "")
    fig.colorbar(mesh, ax=ax, label=f"position standard error ({unit})")
    if poses is not None:
        pts = np.asarray(poses)
        ax.plot(pts[:, 0], pts[:, 1], "o", ms=2.5, mfc="white", mec="black", mew=0.3,
                label="calibration poses")
        ax.legend(loc="upper right", fontsize=8)
    units = robot.mechanism.units
    ax.set_xlabel(f"{robot.mechanism.pose[0]} [{units[robot.mechanism.pose[0]]}]")
    ax.set_ylabel(f"{robot.mechanism.pose[1]} [{units[robot.mechanism.pose[1]]}]")
    ax.set_aspect("equal")
    ax.set_title(title or "predicted end-effector position standard error")
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        from pmcalib.io import atomic_write

        atomic_write(path, data)
    return data
