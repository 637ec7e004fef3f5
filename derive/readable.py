"""Readable forms: derivatives written in the differences a constraint squares.

``2*d1*(O1y*cos(g) + x*sin(g) - O1x*sin(g) - y*cos(g))`` reads better as
``2*d1*((x - O1x)*sin(g) - (y - O1y)*cos(g))``: the differences of a distance
constraint, each kept as one symbol.  Used by the document and by
``pmcalib audit`` for the correct form of a wrong claim.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import sympy as sp


@dataclass(frozen=True)
class Difference:
    """A difference such as ``x - O1x`` that a constraint squares, kept as one symbol.

    ``symbol`` prints as ``(x - O1x)``; ``latex`` is its LaTeX; ``expr`` is what it stands for.
    """

    symbol: sp.Symbol
    expr: sp.Expr
    latex: str


def differences(constraint: sp.Expr) -> list[Difference]:
    """The differences squared in ``constraint`` (``(x - O1x)**2`` gives ``x - O1x``)."""
    bases = sorted({p.base for p in sp.preorder_traversal(constraint)
                    if isinstance(p, sp.Pow) and p.exp == 2 and isinstance(p.base, sp.Add)},
                   key=sp.default_sort_key)
    found = []
    for b in bases:
        terms = sorted(sp.Add.make_args(b), key=lambda t: (t.could_extract_minus_sign(),
                                                            sp.default_sort_key(t)))
        text, tex = "", ""
        for i, t in enumerate(terms):
            neg = t.could_extract_minus_sign()
            mag = -t if neg else t
            sign = (" - " if neg else " + ") if i else ("-" if neg else "")
            text += sign + sp.sstr(mag)
            tex += sign + sp.latex(mag)
        found.append(Difference(sp.Symbol(f"({text})", real=True), b, rf"\left({tex}\right)"))
    return found


def readable(expr: sp.Expr, diffs: Sequence[Difference]) -> sp.Expr:
    """``expr`` rewritten in the differences a constraint squares, where that is shorter.

    ``2*d1*(O1y*cos(g) + x*sin(g) - O1x*sin(g) - y*cos(g))`` becomes
    ``2*d1*((x - O1x)*sin(g) - (y - O1y)*cos(g))``.  One symbol of each
    difference (an intermediate where possible) is solved for, so the result
    is exactly ``expr`` once each difference symbol is replaced by what it
    stands for; the rewriting is kept only if it is no longer than ``expr``.
    """
    if expr.is_Number or not diffs:
        return expr
    solve: dict[sp.Symbol, sp.Expr] = {}
    back: dict[sp.Symbol, sp.Expr] = {}
    for d in diffs:
        choices = sorted((s for s in d.expr.free_symbols if s not in solve
                          and d.expr.coeff(s) in (1, -1)),
                         key=lambda s: (not s.name[:1].isupper(), s.name))
        if not choices:
            continue
        s = choices[0]
        c = d.expr.coeff(s)
        solve[s] = (d.symbol - (d.expr - c * s)) / c
        back[d.symbol] = d.expr
    if not solve:
        return expr
    new = sp.factor_terms(sp.expand(expr.xreplace(solve)))
    if sp.expand(new.xreplace(back) - expr) != 0:  # pragma: no cover - a safety net
        return expr
    return new if sp.count_ops(new) <= sp.count_ops(expr) else expr


