"""The linear least-squares step of Gauss-Newton, done soundly.

Columns of the Jacobian are scaled to unit length (so millimetres and radians
weigh alike), then the scaled problem is solved through its singular value
decomposition: no explicit inverse of JᵀJ, and the singular values tell at once
whether the data can separate every parameter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pmcalib.errors import RankDeficientError

#: Smallest ratio of smallest to largest scaled singular value accepted as full rank.
RANK_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Step:
    """A least-squares step and what it showed about the Jacobian."""

    delta: npt.NDArray[np.float64]
    scale: npt.NDArray[np.float64]  # column norms of J
    singular_values: npt.NDArray[np.float64]  # of the column-scaled J, descending
    vt: npt.NDArray[np.float64]  # right singular vectors (rows), scaled coordinates

    @property
    def condition(self) -> float:
        return float(self.singular_values[0] / self.singular_values[-1])


def describe_combination(names: Sequence[str], scaled: npt.NDArray[np.float64],
                         scale: npt.NDArray[np.float64],
                         threshold: float = 0.1) -> dict[str, float]:
    """The parameters taking part in a null direction, largest part first.

    ``scaled`` is the direction in column-scaled (dimensionless) coordinates,
    which decides who takes part; the weights returned are the same direction
    in the parameters' own units, normalised to the largest part.
    """
    share = np.abs(scaled) / np.max(np.abs(scaled))
    physical = scaled / scale
    lead = int(np.argmax(share))
    weights = physical / abs(physical[lead])
    order = np.argsort(-share)
    return {names[i]: float(weights[i]) for i in order if share[i] >= threshold}


def rank_deficiency_message(names: Sequence[str], combo: dict[str, float]) -> str:
    if len(combo) == 1:
        (name,) = combo
        return (f"the data do not determine parameter {name}: the residuals do not change "
                f"with it; hold it fixed or add poses that move it")
    sign = 1.0 if next(iter(combo.values())) > 0 else -1.0
    terms = " ".join(f"{'+' if sign * w > 0 else '-'} {abs(w):.3g}·{n}"
                     for n, w in combo.items())
    return (f"the data cannot tell apart {', '.join(combo)}: changing them together along "
            f"({terms.lstrip('+ ')}) leaves every residual the same; fix one of them at its "
            f"nominal value or add poses that separate them")


def least_squares_step(
    jac: npt.NDArray[np.float64],
    residual: npt.NDArray[np.float64],
    names: Sequence[str],
    rank_tolerance: float = RANK_TOLERANCE,
) -> Step:
    """Δ minimising ‖J Δ + r‖ for J (M, P), r (M,), or RankDeficientError naming why."""
    scale = np.sqrt(np.einsum("ij,ij->j", jac, jac))
    if np.any(scale == 0):
        j = int(np.flatnonzero(scale == 0)[0])
        combo = {names[j]: 1.0}
        raise RankDeficientError(rank_deficiency_message(names, combo), combo)
    u, s, vt = np.linalg.svd(jac / scale, full_matrices=False)
    if s[-1] <= rank_tolerance * s[0]:
        combo = describe_combination(names, vt[-1], scale)
        raise RankDeficientError(
            f"{rank_deficiency_message(names, combo)} (scaled condition number "
            f"{s[0] / max(s[-1], np.finfo(float).tiny):.2g})",
            combo,
        )
    delta = -(vt.T @ ((u.T @ residual) / s)) / scale
    return Step(delta, scale, s, vt)
