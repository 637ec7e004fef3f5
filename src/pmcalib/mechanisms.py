"""Loading generated mechanisms by name.  Nothing here knows any mechanism."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pmcalib.errors import InputError


def available() -> tuple[str, ...]:
    """Names of the generated mechanisms shipped with this installation."""
    from pmcalib import generated

    return tuple(generated.MECHANISMS)


@dataclass(frozen=True, eq=False)
class Mechanism:
    """A generated mechanism module, with its names and functions.

    Attributes mirror the generated contract: ``params``, ``joints``, ``pose``,
    ``constraint_names``, and the functions ``constraints``,
    ``jacobian_params``, ``jacobian_pose``, ``jacobian_joints``, ``linearize``
    and, where closed forms exist, ``inverse_kinematics`` and
    ``forward_kinematics``.
    """

    module: ModuleType

    @property
    def name(self) -> str:
        return self.module.NAME

    @property
    def title(self) -> str:
        return self.module.TITLE

    @property
    def params(self) -> tuple[str, ...]:
        return self.module.PARAMS

    @property
    def joints(self) -> tuple[str, ...]:
        return self.module.JOINTS

    @property
    def pose(self) -> tuple[str, ...]:
        return self.module.POSE

    @property
    def constraint_names(self) -> tuple[str, ...]:
        return self.module.CONSTRAINTS

    @property
    def units(self) -> dict[str, str]:
        return self.module.UNITS

    @property
    def descriptions(self) -> dict[str, str]:
        return self.module.DESCRIPTIONS

    @property
    def angles(self) -> tuple[str, ...]:
        return self.module.ANGLES

    @property
    def positive(self) -> tuple[str, ...]:
        """Parameters only positive values of which make sense (link lengths)."""
        return self.module.POSITIVE

    @property
    def working_modes(self) -> tuple[str, ...]:
        return self.module.WORKING_MODES

    @property
    def assembly_modes(self) -> tuple[str, ...]:
        return self.module.ASSEMBLY_MODES

    @property
    def has_inverse_kinematics(self) -> bool:
        return hasattr(self.module, "inverse_kinematics")

    @property
    def has_forward_kinematics(self) -> bool:
        return hasattr(self.module, "forward_kinematics")

    @property
    def min_poses(self) -> int:
        """Fewest poses that can determine every parameter (constraints per pose count)."""
        m = len(self.constraint_names)
        return -(-len(self.params) // m)

    def __getattr__(self, attr: str) -> Any:
        # the generated functions: constraints, jacobian_params, linearize, ...
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self.module, attr)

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
        _CACHE[name] = Mechanism(importlib.import_module(f"pmcalib.generated.{name}"))
    return _CACHE[name]
