"""How a mechanism is described to the generator.

A mechanism file in ``derive/mechanisms/`` builds one :class:`Mechanism`: its
declared inputs (parameters, joints, pose coordinates), the named intermediate
points of its vector loop, the loop-closure constraints, and optionally the
closed-form inverse and forward kinematics.  Nothing here knows any particular
mechanism; :mod:`derive.pipeline` turns the description into code and a
document.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp


@dataclass(frozen=True)
class Quantity:
    """A declared input symbol with its unit and meaning.

    ``spread`` is the half-width of the random perturbation used when the
    generator verifies closed forms at random configurations; ``reference`` is
    the centre value (parameters) or ``(lo, hi)`` is the sample range (joints).
    ``positive`` marks a quantity only positive values of which make sense (a
    link length): robot files are checked for it.  The symbol itself carries no
    such assumption, so the derivation is the same either way.
    """

    symbol: sp.Symbol
    unit: str
    description: str
    latex: str
    reference: float = 0.0
    spread: float = 0.0
    sample_range: tuple[float, float] | None = None
    positive: bool = False

    @property
    def name(self) -> str:
        return self.symbol.name


@dataclass(frozen=True)
class Step:
    """One named equation ``symbol = expr`` with a comment, in evaluation order."""

    symbol: sp.Symbol
    expr: sp.Expr
    comment: str
    latex: str


@dataclass(frozen=True)
class Constraint:
    """A loop-closure equation ``name: expr = 0`` and what it says."""

    name: str
    expr: sp.Expr
    comment: str
    latex: str


@dataclass(frozen=True)
class ClosedForm:
    """A closed-form solution: ordered helper steps, then one expression per output.

    ``modes`` are sign symbols (each +1 or -1) that select a branch.
    ``wrap`` names outputs that are angles to be wrapped to (-pi, pi].
    """

    steps: tuple[Step, ...]
    outputs: dict[sp.Symbol, sp.Expr]
    modes: tuple[Quantity, ...]
    explanation: str
    wrap: tuple[sp.Symbol, ...] = ()


@dataclass(frozen=True)
class Drawing:
    """What the runtime draws for a pose: named points (as expressions) and links between them."""

    points: dict[str, tuple[sp.Expr, sp.Expr]]
    links: tuple[tuple[str, str, str], ...]  # (from, to, style: "rail" | "link" | "ground")


@dataclass
class Mechanism:
    """Everything the generator needs to know about one mechanism."""

    name: str
    title: str
    summary: str
    params: tuple[Quantity, ...]
    joints: tuple[Quantity, ...]
    pose: tuple[Quantity, ...]
    intermediates: tuple[Step, ...]
    constraints: tuple[Constraint, ...]
    inverse_kinematics: ClosedForm | None = None
    forward_kinematics: ClosedForm | None = None
    drawing: Drawing | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def inputs(self) -> tuple[Quantity, ...]:
        return self.params + self.joints + self.pose

    def latex_names(self) -> dict[sp.Symbol, str]:
        names: dict[sp.Symbol, str] = {}
        for q in self.inputs:
            names[q.symbol] = q.latex
        for form in (self.inverse_kinematics, self.forward_kinematics):
            if form is not None:
                for m in form.modes:
                    names[m.symbol] = m.latex
                for s in form.steps:
                    names[s.symbol] = s.latex
        for s in self.intermediates:
            names[s.symbol] = s.latex
        return names


def quantity(
    name: str,
    unit: str,
    description: str,
    latex: str | None = None,
    *,
    reference: float = 0.0,
    spread: float = 0.0,
    sample_range: tuple[float, float] | None = None,
    positive: bool = False,
) -> Quantity:
    """Declare a real input symbol (``positive``: only positive values make sense)."""
    return Quantity(
        sp.Symbol(name, real=True),
        unit,
        description,
        latex if latex is not None else sp.latex(sp.Symbol(name)),
        reference,
        spread,
        sample_range,
        positive,
    )


def sign(name: str, description: str, latex: str | None = None) -> Quantity:
    """Declare a branch-selecting sign symbol (+1 or -1)."""
    return quantity(name, "±1", description, latex)


def step(name: str, expr: sp.Expr, comment: str, latex: str | None = None) -> Step:
    """Declare a named intermediate ``name = expr``."""
    return Step(sp.Symbol(name, real=True), sp.sympify(expr), comment,
                latex if latex is not None else sp.latex(sp.Symbol(name)))
