"""Derivatives through the chain rule, kept in terms of the named intermediates.

A constraint depends on a variable directly and through the intermediate
points of the vector loop; :func:`partial` keeps both parts apart, so the
document can show each step (∂f/∂o · ∂o/∂d) and the code can share the named
points.  Nothing here knows a mechanism.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import sympy as sp

from .model import Mechanism, Step, Symbol


@dataclass(frozen=True)
class Partial:
    """d(constraint)/d(variable), kept in terms of the named intermediates.

    ``direct`` is the explicit dependence; ``chain`` lists, for every
    intermediate o the constraint depends on, (o, df/do, do/dvariable).
    """

    constraint: str
    variable: Symbol
    direct: sp.Expr
    chain: tuple[tuple[sp.Symbol, sp.Expr, sp.Expr], ...]
    result: sp.Expr

    @property
    def is_zero(self) -> bool:
        return self.result == 0


def total_derivatives(steps: Sequence[Step], var: sp.Symbol) -> dict[sp.Symbol, sp.Expr]:
    """d(step)/d(var) for every step, each in terms of inputs and earlier steps."""
    total: dict[sp.Symbol, sp.Expr] = {}
    for s in steps:
        d = sp.diff(s.expr, var)
        for earlier, d_earlier in total.items():
            d += sp.diff(s.expr, earlier) * d_earlier
        total[s.symbol] = sp.factor_terms(d)
    return total


def partial(mech: Mechanism, constraint_index: int, var: Symbol,
            total: dict[sp.Symbol, sp.Expr] | None = None) -> Partial:
    """∂f_i/∂var: the direct part plus, per intermediate o, ∂f_i/∂o · do/dvar.

    ``total``: total_derivatives(mech.intermediates, var), if already known."""
    c = mech.constraints[constraint_index]
    if total is None:
        total = total_derivatives(mech.intermediates, var)
    direct = sp.diff(c.expr, var)
    chain = []
    for s in mech.intermediates:
        outer = sp.diff(c.expr, s.symbol)
        inner = total[s.symbol]
        if outer != 0 and inner != 0:
            chain.append((s.symbol, outer, inner))
    result = direct + sum((o * i for _, o, i in chain), sp.Integer(0))
    return Partial(c.name, var, direct, tuple(chain), sp.factor_terms(sp.expand(result)))


def jacobian(mech: Mechanism, group: Sequence[Symbol]) -> list[list[Partial]]:
    """Rows per constraint, columns per variable of ``group``."""
    totals = [total_derivatives(mech.intermediates, v) for v in group]
    return [[partial(mech, i, v, t) for v, t in zip(group, totals, strict=True)]
            for i in range(len(mech.constraints))]


def expand_steps(expr: sp.Expr, steps: Iterable[Step]) -> sp.Expr:
    """Replace named steps by their definitions, latest first."""
    for s in reversed(tuple(steps)):
        expr = expr.subs(s.symbol, s.expr)
    return expr
