"""Loading generated mechanisms by name, checked against the contract.

A generated module (``pmcalib.generated.<name>``) provides what
:data:`pmcalib.contract.ENTRIES` lists; :func:`mechanism` checks it on load and
returns a :class:`Mechanism`, which holds the same things under typed,
snake-case names.  Nothing here knows any mechanism.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from pmcalib import contract
from pmcalib.errors import InputError

Array = npt.NDArray[np.float64]
#: A generated function of (p, q, x), or of (p, x, working) / (p, q, assembly).
Kernel = Callable[[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike], Array]


def available() -> tuple[str, ...]:
    """Names of the generated mechanisms shipped with this installation."""
    from pmcalib import generated

    return tuple(generated.MECHANISMS)


@dataclass(frozen=True, eq=False)
class Mechanism:
    """A generated mechanism: its names, units and functions (see :mod:`pmcalib.contract`).

    Each field is the contract entry of the same meaning (``params`` is
    ``PARAMS``, ``constraint_names`` is ``CONSTRAINTS``, ``drawing_point_names``
    is ``DRAWING_POINTS``, the functions keep their names); the optional ones
    are None where the module has no closed form or no drawing.
    """

    name: str
    title: str
    input_hash: str
    params: tuple[str, ...]
    joints: tuple[str, ...]
    pose: tuple[str, ...]
    constraint_names: tuple[str, ...]
    units: dict[str, str]
    descriptions: dict[str, str]
    positive: tuple[str, ...]
    angles: tuple[str, ...]
    working_modes: tuple[str, ...]
    assembly_modes: tuple[str, ...]
    params_sparsity: tuple[tuple[int, ...], ...]
    pose_sparsity: tuple[tuple[int, ...], ...]
    joints_sparsity: tuple[tuple[int, ...], ...]
    sparse_row_scale: tuple[float, ...]
    drawing_point_names: tuple[str, ...] | None
    drawing_links: tuple[tuple[str, str, str], ...] | None
    drawing_axes: tuple[str, ...] | None
    firmware: dict | None
    constraints: Kernel
    jacobian_params: Kernel
    jacobian_pose: Kernel
    jacobian_joints: Kernel
    linearize: Callable[[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike], tuple[Array, Array]]
    linearize_sparse: Kernel
    linearize_full: Kernel
    inverse_kinematics: Kernel | None
    forward_kinematics: Kernel | None
    drawing_points: Kernel | None

    @classmethod
    def from_module(cls, module: ModuleType | Any) -> Mechanism:
        """Check ``module`` against the contract and take what it provides.

        Raises InputError naming what is missing or malformed.
        """
        found = contract.problems(module)
        if found:
            where = getattr(module, "__name__", repr(module))
            raise InputError(f"generated module {where} does not follow pmcalib's contract: "
                             f"{'; '.join(found)}; regenerate it with `make generate`")
        return cls(**{e.attribute: getattr(module, e.name, None) for e in contract.ENTRIES})

    @property
    def has_inverse_kinematics(self) -> bool:
        return self.inverse_kinematics is not None

    @property
    def has_forward_kinematics(self) -> bool:
        return self.forward_kinematics is not None

    @property
    def has_drawing(self) -> bool:
        return self.drawing_points is not None

    @property
    def min_poses(self) -> int:
        """Fewest poses that can determine every parameter (constraints per pose count)."""
        m = len(self.constraint_names)
        return -(-len(self.params) // m)

    def angle_mask(self, names: Sequence[str]) -> npt.NDArray[np.bool_]:
        """True where ``names`` (e.g. ``mech.params``) are angles, in radians."""
        return np.array([n in self.angles for n in names], dtype=bool)

    def length_mask(self, names: Sequence[str]) -> npt.NDArray[np.bool_]:
        """True where ``names`` are lengths, in the contract's length unit (mm)."""
        return np.array([self.units[n] == contract.LENGTH_UNIT for n in names], dtype=bool)

    def __repr__(self) -> str:
        return f"<mechanism {self.name}: {self.title}>"

_CACHE: dict[str, Mechanism] = {}


def mechanism(name: str | Mechanism) -> Mechanism:
    """The generated mechanism called ``name`` (for example ``"prrr"``)."""
    if isinstance(name, Mechanism):
        return name
    if name not in _CACHE:
        names = available()
        if name not in names:
            raise InputError(
                f"unknown mechanism {name!r}; available: {', '.join(names)}"
            )
        module = importlib.import_module(f"pmcalib.generated.{name}")
        _CACHE[name] = Mechanism.from_module(module)
    return _CACHE[name]
