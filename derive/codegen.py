"""Turn derived expressions into the pieces of vectorised NumPy functions.

Each generated function body is laid out as: inputs unpacked by name, the
named intermediates it needs, numbered common subexpressions (``_tmp0 = …``),
then the outputs.  The printer records every NumPy function it uses, so the
template imports exactly those.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field

import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.series.order import Order

from .declarations import check_declared
from .model import GenerationError, Step

#: Each term's exponent p3 in its match against p1 * p2**p3 (None: no match), once per
#: process: what SymPy's printers compare terms by to sort a sum in order="old".
_POWERS: dict[sp.Expr, sp.Expr | None] = {}


def _power(term: sp.Expr) -> sp.Expr | None:
    if term not in _POWERS:
        p1, p2, p3 = sp.Wild("p1"), sp.Wild("p2"), sp.Wild("p3")
        found = term.match(p1 * p2**p3)
        _POWERS[term] = found[p3] if found and p3 in found else None
    return _POWERS[term]


class OldOrder:
    """order="old" as SymPy's printers sort the terms of a sum (Printer._compare_pretty,
    the same comparisons) with each term matched against p1 * p2**p3 once, not at every
    comparison: the matching was most of the time spent printing."""

    def _compare_pretty(self, a, b) -> int:
        if isinstance(a, Order) and not isinstance(b, Order):
            return 1
        if not isinstance(a, Order) and isinstance(b, Order):
            return -1
        if isinstance(a, sp.Rational) and isinstance(b, sp.Rational):
            left, right = a.p * b.q, b.p * a.q
            return (left > right) - (left < right)
        a3 = _power(a)
        if a3 is not None:
            b3 = _power(b)
            if b3 is not None:
                c = sp.Basic.compare(a3, b3)
                if c != 0:
                    return c
        return sp.Basic.compare(a, b)


class Printer(OldOrder, NumPyPrinter):
    """NumPy printer that names functions bare (``cos``) and records them.

    Each expression is printed once per process (_PRINTED): the modules print many
    of them several times (``constraints`` is cut from ``linearize``, whose statements
    ``linearize_sparse`` and ``linearize_full`` share, and the code without CSE repeats
    the Jacobians), and ordering the terms of a sum is most of the printing.  What a
    print adds to ``module_imports`` is kept with its text and added again."""

    def __init__(self) -> None:
        super().__init__(
            {"fully_qualified_modules": False, "allow_unknown_functions": False, "order": "old"}
        )

    def doprint(self, expr, assign_to=None) -> str:
        if type(self) is not Printer:  # a printer of other settings or state
            return super().doprint(expr, assign_to)
        key = (expr, assign_to)
        hit = _PRINTED.get(key)
        if hit is None:
            kept, self.module_imports = self.module_imports, defaultdict(set)
            try:
                text = super().doprint(expr, assign_to)
                hit = _PRINTED[key] = (text, {m: frozenset(v)
                                              for m, v in self.module_imports.items()})
            finally:
                self.module_imports = kept
        text, imports = hit
        for module, members in imports.items():
            self.module_imports[module] |= members
        return text

    def used(self) -> list[str]:
        names: set[str] = set()
        for module, members in self.module_imports.items():
            if module != "numpy":
                raise GenerationError(f"generated code would need module {module}")
            names |= members
        return sorted(names)


@dataclass
class Body:
    """The statements of one generated function, as (target, code) pairs."""

    intermediates: list[tuple[str, str]] = field(default_factory=list)
    temporaries: list[tuple[str, str]] = field(default_factory=list)
    outputs: list[tuple[str, str]] = field(default_factory=list)
    ops: int = 0

    @property
    def names(self) -> set[str]:
        return {t for t, _ in self.intermediates}


#: (expression, assign_to) -> (the code Printer prints for it, the imports it records).
_PRINTED: dict[tuple, tuple[str, dict[str, frozenset[str]]]] = {}


def needed_steps(exprs: Sequence[sp.Expr], steps: Sequence[Step]) -> list[Step]:
    """The steps the expressions use, directly or through other steps, in order."""
    need: set[sp.Symbol] = set()
    for e in exprs:
        need |= e.free_symbols
    chosen = []
    for s in reversed(tuple(steps)):
        if s.symbol in need:
            chosen.append(s)
            need |= s.expr.free_symbols
    return list(reversed(chosen))


def build_body(
    printer: Printer,
    outputs: Sequence[tuple[str, sp.Expr]],
    steps: Sequence[Step],
    allowed: set[sp.Symbol],
    where: str,
    *,
    cse: bool = True,
) -> Body:
    """Emit ``target = expr`` for each output, sharing common subexpressions.

    ``allowed`` are the function's declared inputs; a step or output that uses
    anything else stops generation.
    """
    body = Body()
    exprs = [e for _, e in outputs]
    declared = set(allowed)
    for s in needed_steps(exprs, steps):
        check_declared(s.expr, declared, f"{where}: {s.symbol.name}")
        declared.add(s.symbol)
        body.intermediates.append((s.symbol.name, printer.doprint(s.expr)))
        body.ops += sp.count_ops(s.expr)
    for (target, e) in outputs:
        check_declared(e, declared, f"{where}: {target}")
    if cse and exprs:
        replacements, reduced = sp.cse(
            exprs, symbols=sp.numbered_symbols("_tmp"), order="canonical"
        )
    else:
        replacements, reduced = [], exprs
    replacements, reduced = _inline_trivial(replacements, reduced)
    for sym, e in replacements:
        body.temporaries.append((sym.name, printer.doprint(e)))
        body.ops += sp.count_ops(e)
    for (target, _), e in zip(outputs, reduced, strict=True):
        body.outputs.append((target, printer.doprint(e)))
        body.ops += sp.count_ops(e)
    return body


def _inline_trivial(replacements, reduced):
    """Put back CSE terms not worth a name (``-x``, ``2*y``): they only hurt reading."""
    pending = list(replacements)
    kept = []
    while pending:
        sym, e = pending.pop(0)
        if sp.count_ops(e) <= 1 and len(e.free_symbols) <= 1 and not e.has(sp.Function):
            sub = {sym: e}
            pending = [(s, v.xreplace(sub)) for s, v in pending]
            reduced = [r.xreplace(sub) for r in reduced]
            continue
        kept.append((sym, e))
    # renumber so the names stay consecutive
    names = {s: sp.Symbol(f"_tmp{i}") for i, (s, _) in enumerate(kept)}
    kept = [(names[s], v.xreplace(names)) for s, v in kept]
    return kept, [r.xreplace(names) for r in reduced]


def gather(expr: sp.Expr) -> sp.Expr:
    """``expr`` regrouped on its function calls and factored: fewer array operations.

    ``-2 x cos t + 2 O_x cos t`` becomes ``2 (O_x - x) cos t``, so that one CSE
    can share ``O_x - x`` with the residual it came from.
    """
    funcs = sorted(expr.atoms(sp.Function), key=sp.default_sort_key)
    return sp.factor_terms(sp.collect(sp.expand(expr), funcs))


def build_shared_body(
    printer: Printer,
    outputs: Sequence[tuple[str, sp.Expr]],
    steps: Sequence[Step],
    allowed: set[sp.Symbol],
    where: str,
    *,
    cse: bool = True,
    emit: Sequence[tuple[int, str]] | None = None,
) -> Body:
    """Like :func:`build_body`, but one CSE over the intermediate points and the outputs.

    Subexpressions shared between a point and an output (``cos(γ2 + θ2)``) are
    computed once, so the points are listed among the numbered terms, each after
    the terms it uses.  This is the layout for speed (``linearize``,
    ``linearize_sparse``).  With ``emit``, (index, target) pairs, only those
    outputs are written, under new targets, with just the statements they need:
    ``constraints`` is so cut from ``linearize``, and the two give the same bits.
    """
    body = Body()
    exprs = [e for _, e in outputs]
    chosen = needed_steps(exprs, steps)
    declared = set(allowed)
    for s in chosen:
        check_declared(s.expr, declared, f"{where}: {s.symbol.name}")
        declared.add(s.symbol)
    for (target, e) in outputs:
        check_declared(e, declared, f"{where}: {target}")
    everything = [s.expr for s in chosen] + exprs
    if cse and everything:
        replacements, reduced = sp.cse(
            everything, symbols=sp.numbered_symbols("_cse"), order="canonical"
        )
    else:
        replacements, reduced = [], everything
    points = [(s.symbol, e) for s, e in zip(chosen, reduced, strict=False)]
    replacements, reduced_all = _inline_trivial(
        replacements, [e for _, e in points] + list(reduced[len(chosen):])
    )
    points = [(s, e) for (s, _), e in zip(points, reduced_all, strict=False)]
    # every statement after those it uses, points in their own order
    pending = list(replacements) + points
    defined = set(allowed)
    ordered = []
    while pending:
        i = next(i for i, (_, e) in enumerate(pending) if e.free_symbols <= defined)
        sym, e = pending.pop(i)
        defined.add(sym)
        ordered.append((sym, e))
    results = [(target, e) for (target, _), e in
               zip(outputs, reduced_all[len(chosen):], strict=True)]
    if emit is not None:
        results = [(target, results[i][1]) for i, target in emit]
        need: set[sp.Symbol] = set()
        for _, e in results:
            need |= e.free_symbols
        kept = []
        for sym, e in reversed(ordered):
            if sym in need:
                kept.append((sym, e))
                need |= e.free_symbols
        ordered = list(reversed(kept))
    for sym, e in ordered:
        body.temporaries.append((sym.name, printer.doprint(e)))
        body.ops += sp.count_ops(e)
    for target, e in results:
        body.outputs.append((target, printer.doprint(e)))
        body.ops += sp.count_ops(e)
    return body
