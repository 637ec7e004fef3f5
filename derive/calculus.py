"""Generic derivation machinery: declared-symbol checks, chain-rule derivatives,
and verification of closed-form kinematics.  Nothing here knows a mechanism."""

from __future__ import annotations

import contextlib
import itertools
import random
import signal
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import mpmath
import sympy as sp

from derive.model import ClosedForm, Mechanism, Step, Symbol


class GenerationError(Exception):
    """The mechanism description cannot be turned into code."""


# --- Declared symbols ----------------------------------------------------------


def check_declared(expr: sp.Expr, allowed: set[sp.Symbol], where: str) -> None:
    """Refuse an expression that uses a symbol that is not a declared input."""
    unknown = sorted(s.name for s in expr.free_symbols - allowed)
    if unknown:
        raise GenerationError(
            f"{where} uses undeclared symbol(s) {', '.join(unknown)}; declare them as "
            "parameters, joints, pose coordinates or intermediate steps"
        )


def check_mechanism(mech: Mechanism) -> None:
    """Every equation may use only declared inputs and the steps defined before it."""
    names = [q.name for q in mech.inputs] + [s.symbol.name for s in mech.intermediates]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise GenerationError(f"{mech.name}: symbol(s) declared twice: {', '.join(dupes)}")
    inputs = {q for q in mech.inputs}
    allowed = set(inputs)
    for s in mech.intermediates:
        check_declared(s.expr, allowed, f"{mech.name}: intermediate {s.symbol.name}")
        allowed.add(s.symbol)
    for c in mech.constraints:
        check_declared(c.expr, allowed, f"{mech.name}: constraint {c.name}")
    if mech.drawing is not None:
        for name, (px, py) in mech.drawing.points.items():
            check_declared(px, allowed, f"{mech.name}: drawing point {name}")
            check_declared(py, allowed, f"{mech.name}: drawing point {name}")
    pose = {q for q in mech.pose}
    joints = {q for q in mech.joints}
    params = {q for q in mech.params}
    for label, form, given, solved in (
        ("inverse kinematics", mech.inverse_kinematics, pose, joints),
        ("forward kinematics", mech.forward_kinematics, joints, pose),
    ):
        if form is None:
            continue
        if set(form.outputs) != solved:
            raise GenerationError(
                f"{mech.name}: {label} must give exactly "
                f"{', '.join(sorted(s.name for s in solved))}"
            )
        ok = params | given | {m for m in form.modes}
        for s in form.steps:
            check_declared(s.expr, ok, f"{mech.name}: {label} step {s.symbol.name}")
            ok.add(s.symbol)
        for out, expr in form.outputs.items():
            check_declared(expr, ok, f"{mech.name}: {label} of {out.name}")


# --- Derivatives through the chain rule ------------------------------------------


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


def partial(mech: Mechanism, constraint_index: int, var: Symbol) -> Partial:
    c = mech.constraints[constraint_index]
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
    return [[partial(mech, i, v) for v in group] for i in range(len(mech.constraints))]


def expand_steps(expr: sp.Expr, steps: Iterable[Step]) -> sp.Expr:
    """Replace named steps by their definitions, latest first."""
    for s in reversed(tuple(steps)):
        expr = expr.subs(s.symbol, s.expr)
    return expr


# --- Verification of closed forms -------------------------------------------------


@dataclass(frozen=True)
class Verification:
    """How a closed form was shown to satisfy the constraints."""

    label: str
    symbolic: tuple[str, ...]  # "f1, s1 = +1" entries shown symbolically
    numeric: tuple[str, ...]  # entries left to the numeric check
    configurations: int  # random configurations checked numerically
    round_trips: int  # of which IK/FK gave the configuration back
    tolerance: float


def _mode_values(modes: Sequence[Symbol]) -> list[dict[sp.Symbol, int]]:
    return [
        dict(zip((m for m in modes), signs, strict=True))
        for signs in itertools.product((1, -1), repeat=len(modes))
    ]


def _mode_label(values: dict[sp.Symbol, int]) -> str:
    return ", ".join(f"{s.name} = {v:+d}" for s, v in values.items())


def _substituted(mech: Mechanism, form: ClosedForm, modes: dict[sp.Symbol, int]) -> list:
    """Each constraint with the closed form's outputs put in, as (name, expression).

    Intermediates that do not depend on the solved variables (O1, O2 for the
    forward kinematics, say) stay as named symbols on both sides, which keeps
    the identity small; the others are expanded.
    """
    solved = set(form.outputs)
    atomic = [
        s for s in mech.intermediates
        if not (expand_steps(s.expr, mech.intermediates).free_symbols & solved)
    ]
    atomic_symbols = {s.symbol for s in atomic}
    own = [s for s in form.steps if s.symbol not in atomic_symbols]
    outs = {k: expand_steps(v, own).subs(modes) for k, v in form.outputs.items()}
    expand = [s for s in mech.intermediates if s.symbol not in atomic_symbols]
    result = []
    for c in mech.constraints:
        f = expand_steps(c.expr, expand)
        if not (f.free_symbols & solved):
            continue
        result.append((c.name, f.subs(outs), modes))
    return result


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Raise TimeoutError in the block after ``seconds`` (POSIX; no limit elsewhere)."""
    if not hasattr(signal, "setitimer"):
        yield
        return

    def expired(signum, frame):
        raise TimeoutError

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _is_zero_symbolically(expr: sp.Expr) -> bool:
    """Show ``expr == 0`` as a polynomial identity, or give up (return False).

    Trigonometric functions are expanded; cos g and sin g of each angle symbol
    become new symbols c, s with c**2 + s**2 = 1, and every square root sqrt(A)
    becomes a symbol r with r**2 = A.  The numerator of the resulting rational
    function is then reduced modulo those relations (their leading terms are
    powers of distinct symbols, so they form a Groebner basis): a zero
    remainder proves the identity.  Anything else (an inverse trigonometric
    function left over, say) falls back to the numeric check.
    """
    e = sp.expand_trig(sp.sympify(expr))
    relations: list[sp.Expr] = []
    gens: list[sp.Symbol] = []
    radicals: list[sp.Symbol] = []
    counter = itertools.count()
    for f in sorted(e.atoms(sp.cos, sp.sin), key=sp.default_sort_key):
        if not f.args[0].is_Symbol:
            return False
    for g in sorted({f.args[0] for f in e.atoms(sp.cos, sp.sin)}, key=sp.default_sort_key):
        c, s = sp.Dummy(f"c{next(counter)}"), sp.Dummy(f"s{next(counter)}")
        e = e.xreplace({sp.cos(g): c, sp.sin(g): s})
        relations.append(c**2 + s**2 - 1)
        gens += [c, s]
    while True:
        halves = [p for p in e.atoms(sp.Pow) if p.exp.is_Rational and p.exp.q == 2]
        if not halves:
            break
        # outermost first: a radicand may itself hold a square root
        base = max((p.base for p in halves), key=sp.count_ops)
        r = sp.Dummy(f"r{next(counter)}")
        e = e.replace(
            lambda t, b=base: t.is_Pow and t.base == b and t.exp.is_Rational and t.exp.q == 2,
            lambda t, r=r: r ** t.exp.p,
        )
        relations.append(r**2 - base)
        radicals.append(r)
    if e.atoms(sp.Function):
        return False
    numerator = sp.numer(sp.together(e))
    if numerator == 0:
        return True
    # radicals before trigonometric symbols before the rest, outermost radical first,
    # so that each relation's leading term is a power of its own new symbol
    gens = radicals + gens
    rest = sorted(numerator.free_symbols - set(gens), key=sp.default_sort_key)
    relations = [sp.numer(sp.together(rel)) for rel in relations]
    try:
        basis = sp.groebner(relations, *gens, *rest, order="lex")
        remainder = basis.reduce(sp.expand(numerator))[1]
    except sp.PolynomialError:
        return False
    return sp.expand(remainder) == 0


def verify_symbolically(
    mech: Mechanism, form: ClosedForm, seconds: float = 2.0
) -> tuple[list[str], list[str]]:
    """Try to prove each constraint zero under each mode; returns (shown, left)."""
    shown, left, seen = [], [], set()
    for modes in _mode_values(form.modes):
        for name, expr, _ in _substituted(mech, form, modes):
            relevant = {k: v for k, v in modes.items() if k in _mode_dependence(mech, form, name)}
            label = f"{name} with {_mode_label(relevant)}" if relevant else name
            if label in seen:
                continue
            seen.add(label)
            try:
                with _time_limit(seconds):
                    ok = _is_zero_symbolically(expr)
            except TimeoutError:
                ok = False
            (shown if ok else left).append(label)
    return shown, left


def _mode_dependence(mech: Mechanism, form: ClosedForm, constraint: str) -> set[sp.Symbol]:
    """The mode symbols that reach ``constraint`` through the outputs it uses."""
    c = next(c for c in mech.constraints if c.name == constraint)
    f = expand_steps(c.expr, mech.intermediates)
    modes = {m for m in form.modes}
    found: set[sp.Symbol] = set()
    for out, expr in form.outputs.items():
        if out in f.free_symbols:
            found |= expand_steps(expr, form.steps).free_symbols & modes
    return found


class _Numeric:
    """The mechanism's equations as mpmath functions of plain numbers."""

    def __init__(self, mech: Mechanism) -> None:
        self.mech = mech
        params = [q for q in mech.params]
        joints = [q for q in mech.joints]
        pose = [q for q in mech.pose]
        f = [expand_steps(c.expr, mech.intermediates) for c in mech.constraints]
        self.f = sp.lambdify(params + joints + pose, f, modules="mpmath")
        self.ik = self._closed(mech.inverse_kinematics, params + pose, joints)
        self.fk = self._closed(mech.forward_kinematics, params + joints, pose)

    @staticmethod
    def _closed(form: ClosedForm | None, args: list, outputs: list):
        if form is None:
            return None
        exprs = [expand_steps(form.outputs[o], form.steps) for o in outputs]
        return sp.lambdify(args + [m for m in form.modes], exprs, modules="mpmath")


def _real(values: Sequence) -> list[mpmath.mpf] | None:
    out = []
    for v in values:
        v = mpmath.mpmathify(v)
        if isinstance(v, mpmath.mpc):
            if abs(v.imag) > mpmath.mpf(10) ** (-20):
                return None
            v = v.real
        if not mpmath.isfinite(v):
            return None
        out.append(v)
    return out


def _angle_close(a: mpmath.mpf, b: mpmath.mpf, tol: float) -> bool:
    d = (a - b + mpmath.pi) % (2 * mpmath.pi) - mpmath.pi
    return abs(d) < tol


def verify_numerically(
    mech: Mechanism,
    *,
    samples: int = 150,
    tolerance: float = 1e-12,
    seed: int = 20211209,
    minimum: int = 50,
) -> dict[str, tuple[int, int]]:
    """At random configurations, closed forms must satisfy every constraint.

    Joints are drawn in their sample ranges and parameters near their
    references.  For each assembly mode, FK gives a pose; the constraints must
    vanish there to ``tolerance``; IK of that pose in every working mode must
    satisfy them too, and one working mode must give the joints back.  A
    mechanism without closed-form FK draws poses in their sample ranges
    instead and checks the IK of each (no round trips then).
    Returns, per closed form, (configurations checked, round trips).
    """
    num = _Numeric(mech)
    rng = random.Random(seed)
    mpmath.mp.dps = 30
    checked = {"forward kinematics": 0, "inverse kinematics": 0}
    trips = {"forward kinematics": 0, "inverse kinematics": 0}
    fk_modes = _mode_values(mech.forward_kinematics.modes) if num.fk else []
    ik_modes = _mode_values(mech.inverse_kinematics.modes) if num.ik else []
    angular = [q.unit == "rad" for q in mech.joints]

    def assert_closed(label: str, p, q, x) -> None:
        residual = max(abs(v) for v in num.f(*p, *q, *x))
        if residual > tolerance:
            raise GenerationError(
                f"{mech.name}: {label} does not satisfy the constraints: |f| = "
                f"{mpmath.nstr(residual, 3)} > {tolerance:g} at params="
                f"{[float(v) for v in p]}, joints={[float(v) for v in q]}, "
                f"pose={[float(v) for v in x]}"
            )

    sampled = mech.joints if num.fk else mech.pose
    unranged = [s.name for s in sampled if s.sample_range is None]
    if (num.fk or num.ik) and unranged:
        raise GenerationError(
            f"{mech.name}: give {', '.join(unranged)} a sample_range: the closed forms are "
            f"verified at random {'joints' if num.fk else 'poses'}"
        )

    for _ in range(samples if (num.fk or num.ik) else 0):
        p = [mpmath.mpf(q.reference + q.spread * rng.uniform(-1, 1)) for q in mech.params]
        if not num.fk:
            # no forward kinematics: check the inverse kinematics at random poses
            x = [mpmath.mpf(rng.uniform(*c.sample_range)) for c in mech.pose]
            for ik_mode in ik_modes:
                q_ik = _real(num.ik(*p, *x, *ik_mode.values()))
                if q_ik is not None:
                    assert_closed(f"inverse kinematics ({_mode_label(ik_mode)})", p, q_ik, x)
                    checked["inverse kinematics"] += 1
            continue
        q = [mpmath.mpf(rng.uniform(*j.sample_range)) for j in mech.joints]
        for fk_mode in fk_modes:
            x = _real(num.fk(*p, *q, *fk_mode.values()))
            if x is None:
                continue
            assert_closed("forward kinematics", p, q, x)
            checked["forward kinematics"] += 1
            trip = False
            for ik_mode in ik_modes:
                q_ik = _real(num.ik(*p, *x, *ik_mode.values()))
                if q_ik is None:
                    continue
                assert_closed(f"inverse kinematics ({_mode_label(ik_mode)})", p, q_ik, x)
                checked["inverse kinematics"] += 1
                same = all(
                    _angle_close(a, b, 1e-9) if ang else abs(a - b) < 1e-9
                    for a, b, ang in zip(q_ik, q, angular, strict=True)
                )
                trip = trip or same
            if ik_modes:
                if not trip:
                    raise GenerationError(
                        f"{mech.name}: no working mode of the inverse kinematics gives the "
                        f"joints {[float(v) for v in q]} back from the pose "
                        f"{[float(v) for v in x]}"
                    )
                trips["inverse kinematics"] += 1
                trips["forward kinematics"] += 1
    for label, n in checked.items():
        form = mech.forward_kinematics if label.startswith("forward") else mech.inverse_kinematics
        if form is not None and n < minimum:
            raise GenerationError(
                f"{mech.name}: only {n} reachable random configurations for {label}; widen "
                "the parameters' spreads or the joints' sample ranges"
            )
    return {k: (checked[k], trips[k]) for k in checked}


def verify(mech: Mechanism, tolerance: float = 1e-12) -> list[Verification]:
    """Verify every closed form, symbolically where SymPy can, and always numerically."""
    numeric = verify_numerically(mech, tolerance=tolerance)
    result = []
    for label, form in (
        ("inverse kinematics", mech.inverse_kinematics),
        ("forward kinematics", mech.forward_kinematics),
    ):
        if form is None:
            continue
        shown, left = verify_symbolically(mech, form)
        n, trips = numeric[label]
        result.append(Verification(label, tuple(shown), tuple(left), n, trips, tolerance))
    return result


# --- Readable forms -------------------------------------------------------------------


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


# --- Structural identifiability ---------------------------------------------------------


@dataclass(frozen=True)
class Unseparable:
    """Parameters that enter the constraints only through fewer derived constants.

    Under a data pattern (some joints never move), the intermediates in
    ``constants`` take one value for every pose; the parameters ``params``
    reach the constraints only through them, so the moves ``directions`` (each
    a parameter → rate mapping, symbolic) change no residual.
    """

    constants: tuple[sp.Symbol, ...]
    params: tuple[Symbol, ...]
    directions: tuple[dict[sp.Symbol, sp.Expr], ...]


def unseparable(mech: Mechanism, fixed: Sequence[Symbol]) -> Unseparable | None:
    """The parameter moves invisible to the constraints when the ``fixed`` joints never move.

    Pose coordinates and the other joints vary from pose to pose; an
    intermediate that depends on parameters and fixed joints only is then a
    constant.  Parameters seen by the constraints only through such constants
    can move along the null space of ∂(constants)/∂(parameters) unnoticed.
    Returns None when there is no such move.
    """
    params = {q for q in mech.params}
    still = params | {q for q in fixed}
    constants, others = [], []
    for s in mech.intermediates:
        full = expand_steps(s.expr, mech.intermediates)
        if full.free_symbols <= still and full.free_symbols & params:
            constants.append((s, full))
        else:
            others.append(s)
    if not constants:
        return None
    direct = set()
    for c in mech.constraints:
        direct |= expand_steps(c.expr, others).free_symbols
    hidden = [q for q in mech.params
              if q not in direct and any(q in f.free_symbols
                                                for _, f in constants)]
    if not hidden:
        return None
    # columns last parameter first, so that the free variables of the null space (each
    # set to 1 in turn) are the earliest parameters (lengths, angles) and the later ones
    # (base points) absorb them
    order = hidden[::-1]
    jac = sp.Matrix([[sp.diff(f, q) for q in order] for _, f in constants])
    null = jac.nullspace(simplify=True)
    if not null:
        return None
    directions = tuple(
        {q: e for q, e in ((q, sp.simplify(v[order.index(q)])) for q in hidden) if e != 0}
        for v in reversed(null)
    )
    used = [s.symbol for s, f in constants if any(q in f.free_symbols for q in hidden)]
    return Unseparable(tuple(used), tuple(hidden), directions)
