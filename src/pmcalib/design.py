"""Optimal calibration poses: D-optimal selection by a Fedorov exchange.

Among candidate poses (the usable points of a fine workspace grid), choose K
that maximise det(Σᵢ Jᵢᵀ Jᵢ), the information of the chosen formulation's
identification Jacobian at the nominal parameters: the smallest confidence
ellipsoid of the parameters for the budget.  Each pose contributes a block
Jᵢ (k, P); adding or removing it changes the determinant by the factor
det(I ± Jᵢ M⁻¹ Jᵢᵀ), so a greedy start and the exchange passes need only
small k × k determinants over all candidates at once.  Nothing here knows
any mechanism.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pmcalib.calibration import DEFAULT_FORMULATION, FORMULATIONS, Model, fixed_mask
from pmcalib.errors import InputError
from pmcalib.robot import Robot
from pmcalib.selection import grid, reachable, singularity_margin
from pmcalib.stats import position_std, symmetric_inverse

Array = npt.NDArray[np.float64]

#: Fine grid step (as a share of the mean mm workspace range) for candidate poses:
#: 0.5 mm on a 200 mm workspace.  A fine grid lets the distinct chosen poses
#: cluster tightly around the few best places, as an optimal design wants.
CANDIDATE_STEP = 0.0025
STRATEGIES = ("uniform", "d-optimal")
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
    mm = np.array([mech.units[n] == "mm" for n in mech.pose])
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
    return np.array([PARAMETER_TOLERANCE["rad" if mech.units[n] == "rad" else "length"]
                     for n in mech.params])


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
    model = Model(mech, formulation, np.asarray(joints, dtype=np.float64),
                  np.asarray(poses, dtype=np.float64), sx**2, sq, robot.assembly_arg)
    _, jac, _ = model.evaluate(p)
    return jac[:, :, ~fixed_mask(mech, fix)]


def _gain(blocks: Array, minv: Array) -> Array:
    """det(I + Jᵢ M⁻¹ Jᵢᵀ) for every block Jᵢ (k, P), through one matrix product."""
    n, k, p = blocks.shape
    w, v = np.linalg.eigh(minv)
    root = v * np.sqrt(np.clip(w, 0, None))  # M⁻¹ = root rootᵀ
    y = (blocks.reshape(n * k, p) @ root).reshape(n, k, p)
    if k == 1:
        return 1.0 + np.einsum("nip,nip->n", y, y)
    s = np.matmul(y, y.transpose(0, 2, 1))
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
        swapped = False
        for i in np.repeat(np.arange(n), count):
            reduced = info - j[i].T @ j[i]
            g = _gain(j, symmetric_inverse(reduced + ridge))
            current = g[i]
            if distinct:
                g[count > 0] = -np.inf
            best = int(np.argmax(g))
            if g[best] > current * (1 + 1e-9):
                count[i] -= 1
                count[best] += 1
                info = reduced + j[best].T @ j[best]
                swapped = True
        if not swapped:
            break
    return np.repeat(np.arange(n), count)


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


def select(robot: Robot, budget: int, strategy: str = "d-optimal", *,
           formulation: str = DEFAULT_FORMULATION, distinct: bool = True,
           step: float | None = None, margin: float = MIN_MARGIN,
           joint_std: npt.ArrayLike | None = None,
           fix: Iterable[str] | str | None = None,
           tolerance: float | dict[str, float] | None = None) -> tuple[Array, Array]:
    """Joints and poses of ``budget`` calibration poses by ``strategy``.

    ``uniform`` is the seed's grid (pmcalib.selection.select_uniform: the finest
    with at most ``budget`` usable points); ``d-optimal`` picks from the usable
    points of a fine grid (``step``, default grid_step()) that the real
    robot reaches even if its parameters are ``tolerance`` off (see
    candidates(); 0 turns the guard off), to maximise det(JᵀJ) of
    ``formulation`` at the nominal parameters.
    """
    if strategy not in STRATEGIES:
        raise InputError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
    if strategy == "uniform":
        from pmcalib.selection import select_uniform

        sel = select_uniform(robot, budget=budget, min_margin=margin)
        return sel.joints, sel.poses
    cand = candidates(robot, step, margin, tolerance=tolerance)
    sx = max(robot.noise_std, 1e-12) if joint_std is not None else 1.0
    blocks = information_blocks(robot, cand.joints, cand.poses, formulation=formulation,
                                pose_std=sx, joint_std=joint_std, fix=fix)
    idx = d_optimal(blocks, budget, distinct=distinct)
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
