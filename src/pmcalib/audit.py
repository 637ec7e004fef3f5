"""``pmcalib audit FILE``: check hand-derived formulas against the machine derivation.

FILE holds claims, one per line, in plain math notation; ``#`` starts a comment::

    f1 = (x - O1x)^2 + (y - O1y)^2 - l21^2
    df2/dP2x = -2*(x - O2x)
    df1/dgamma2 = 0 = df1/dl12          # a chain: every side must agree

A side is either what is claimed about (a constraint such as ``f1``, an
intermediate of the vector loop such as ``O1x``, or a derivative written
``df1/dP1x``, ``d f1 / d P1x`` or ``∂f1/∂P1x``, with respect to a parameter,
joint, pose coordinate or intermediate) or an expression.  Expressions
may use the mechanism's parameters, joints, pose coordinates and
intermediates, numbers, ``pi``, ``+ - * / ** ^`` and the functions sin, cos,
tan, sqrt, atan2, exp and log.  Greek letters are read as their names
(``γ1`` is ``gamma1``), ``−`` as ``-`` and ``·`` as ``*``.

The text is never evaluated: each side is parsed by :mod:`ast` and only the
node kinds above are turned into SymPy expressions; anything else (attribute
access, calls of other functions, lambdas, subscripts, comprehensions,
exponents above 64, …) makes the claim *unreadable* without running it.

A claim is *correct* when every side equals the derivation's expression at
12 random configurations, evaluated with 30 significant digits (intermediates
are replaced by their definitions first): 6 valid ones, where every
constraint vanishes, and 6 arbitrary ones, so that a formula that differs
from the truth by a multiple of a constraint is caught too.  A *wrong* claim
is shown with the correct expression and a counterexample, at a valid
configuration where there is one.

Exit status: 0 every claim is correct; 1 some claim is wrong (and all are
readable); 2 the file cannot be read, holds no claim, or has an unreadable
claim — an audit that had to skip a line cannot vouch for the file.  The
readable claims are still checked and reported.

SymPy and the ``derive/`` folder of a source checkout are needed (``pip
install -e ".[derive]"``); ``import pmcalib`` never imports SymPy.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import importlib
import math
import re
import sys
import unicodedata
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

INSTALL_HINT = (
    'pmcalib audit needs SymPy and the derivation in derive/: from a source checkout run\n'
    '    pip install -e ".[derive]"'
)

#: Functions a claim may call, with their number of arguments.
FUNCTIONS = {"sin": 1, "cos": 1, "tan": 1, "sqrt": 1, "atan2": 2, "exp": 1, "log": 1}
CONSTANTS = ("pi",)
MAX_LINE = 2000  # characters in one claim
MAX_NODES = 400  # syntax-tree nodes in one side
MAX_EXPONENT = 64  # largest numeric exponent
MAX_DIGITS = 30  # longest number literal
VALID, ARBITRARY = 6, 6  # configurations of each kind
TOLERANCE = 1e-12  # relative, at 30 significant digits

_NODE_WORDS = {
    ast.Attribute: "attribute access", ast.Lambda: "a lambda", ast.Subscript: "subscripts",
    ast.ListComp: "a comprehension", ast.SetComp: "a comprehension",
    ast.DictComp: "a comprehension", ast.GeneratorExp: "a comprehension",
    ast.Compare: "a comparison", ast.BoolOp: "and/or", ast.IfExp: "if/else",
    ast.NamedExpr: "an assignment", ast.Starred: "unpacking", ast.List: "a list",
    ast.Tuple: "a tuple", ast.Set: "a set", ast.Dict: "a dictionary",
    ast.JoinedStr: "a string", ast.Await: "await", ast.Yield: "yield",
    ast.YieldFrom: "yield", ast.Slice: "a slice",
}
_OPS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow)
_ALLOWED_NODES = (ast.Expression, ast.Load, ast.Name, ast.Constant, ast.Call, ast.BinOp,
                  ast.UnaryOp, ast.UAdd, ast.USub, *_OPS)
_DERIVATIVE = re.compile(r"^\s*[d∂]\s*([A-Za-z_]\w*)\s*/\s*[d∂]\s*([A-Za-z_]\w*)\s*$")
_MECHANISM = re.compile(r"^\s*#\s*mechanism\s*:\s*(\w+)\s*$")


class Unreadable(Exception):
    """A claim that is refused without being evaluated; the message says why."""


class NeedsDerive(Exception):
    """SymPy or the derive/ folder is missing."""


# --- Safe parsing --------------------------------------------------------------------


def normalise(text: str) -> str:
    """Plain ASCII: Greek letters by name, unicode operators, ``^`` as ``**``."""
    out = []
    for ch in text:
        if ch in "−–":
            out.append("-")
        elif ch in "·×⋅":
            out.append("*")
        elif ch == "²":
            out.append("^2")
        elif ch == "³":
            out.append("^3")
        elif ch == "π":
            out.append("pi")
        elif ch != "∂" and ord(ch) > 127 and unicodedata.name(ch, "").startswith("GREEK SMALL"):
            out.append(unicodedata.name(ch).split()[-1].lower())
        else:
            out.append(ch)
    return "".join(out).replace("^", "**")


def closest(name: str, allowed: list[str]) -> list[str]:
    """Allowed names that look like ``name`` (case ignored), best first."""
    exact = [a for a in allowed if a.lower() == name.lower()]
    lower = {a.lower(): a for a in allowed}
    near = [lower[m] for m in difflib.get_close_matches(name.lower(), list(lower), n=3,
                                                        cutoff=0.5)]
    return list(dict.fromkeys(exact + near))[:3]


def parse_side(text: str) -> ast.expr:
    """The syntax tree of one side, refused unless it is plain arithmetic."""
    if len(text) > MAX_LINE:
        raise Unreadable(f"longer than {MAX_LINE} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        hint = ""
        if re.search(r"\d\s*[A-Za-z(]|\)\s*[A-Za-z0-9(]", text):
            hint = " (write every product with '*', e.g. 2*a, not 2a)"
        raise Unreadable(f"cannot parse '{text.strip()}': {exc.msg}{hint}") from None
    except (ValueError, RecursionError, MemoryError):
        raise Unreadable(f"cannot parse '{text.strip()}'") from None
    count = 0
    for node in ast.walk(tree):
        count += 1
        if count > MAX_NODES:
            raise Unreadable(f"more than {MAX_NODES} terms")
        if isinstance(node, _ALLOWED_NODES):
            continue
        if isinstance(node, ast.operator):
            raise Unreadable(f"operator {type(node).__name__} is not arithmetic")
        word = next((w for k, w in _NODE_WORDS.items() if isinstance(node, k)),
                    type(node).__name__)
        raise Unreadable(f"{word} is not allowed (only numbers, names, + - * / ** and "
                         f"the functions {', '.join(FUNCTIONS)})")
    return tree.body


def to_sympy(node: ast.expr, symbols: dict[str, Any], also: Sequence[str] = ()) -> Any:
    """Build the SymPy expression of a checked tree; every name must be in ``symbols``.

    ``also`` are further names to suggest for an unknown one (the constraints).
    """
    import sympy as sp

    def build(n: ast.expr) -> Any:
        if isinstance(n, ast.Constant):
            v = n.value
            if type(v) is int:
                if len(str(abs(v))) > MAX_DIGITS:
                    raise Unreadable(f"number with more than {MAX_DIGITS} digits")
                return sp.Integer(v)
            if type(v) is float:
                if not math.isfinite(v):
                    raise Unreadable(f"number {v} is not finite")
                return sp.Rational(repr(v))
            raise Unreadable(f"{type(v).__name__} constant {v!r} is not a number")
        if isinstance(n, ast.Name):
            if n.id in symbols:
                return symbols[n.id]
            if n.id == "pi":
                return sp.pi
            if n.id in FUNCTIONS:
                raise Unreadable(f"{n.id} is a function: write {n.id}(...)")
            near = closest(n.id, sorted(symbols) + list(also))
            tail = f"; did you mean {', '.join(near)}?" if near else ""
            raise Unreadable(f"unknown name '{n.id}'{tail}")
        if isinstance(n, ast.UnaryOp):
            v = build(n.operand)
            return -v if isinstance(n.op, ast.USub) else v
        if isinstance(n, ast.Call):
            if not isinstance(n.func, ast.Name) or n.func.id not in FUNCTIONS:
                what = n.func.id if isinstance(n.func, ast.Name) else ast.unparse(n.func)[:40]
                raise Unreadable(f"call of '{what}' is not allowed (functions: "
                                 f"{', '.join(FUNCTIONS)})")
            if n.keywords or len(n.args) != FUNCTIONS[n.func.id]:
                raise Unreadable(f"{n.func.id} takes {FUNCTIONS[n.func.id]} argument(s)")
            args = [build(a) for a in n.args]
            fn = {"sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "sqrt": sp.sqrt,
                  "atan2": sp.atan2, "exp": sp.exp, "log": sp.log}[n.func.id]
            return fn(*args)
        if isinstance(n, ast.BinOp):
            a, b = build(n.left), build(n.right)
            if isinstance(n.op, ast.Add):
                return a + b
            if isinstance(n.op, ast.Sub):
                return a - b
            if isinstance(n.op, ast.Mult):
                return a * b
            if isinstance(n.op, ast.Div):
                if b == 0:
                    raise Unreadable("division by zero")
                return a / b
            if isinstance(n.op, ast.Pow):
                if b.is_Number:
                    if abs(b) > MAX_EXPONENT:
                        raise Unreadable(f"exponent {b} is too large (at most {MAX_EXPONENT})")
                    if a.is_Number and a != 0 and abs(float(b) * math.log10(
                            float(abs(a)))) > 300:
                        raise Unreadable("number too large (or too small)")
                    if a == 0 and b < 0:
                        raise Unreadable("division by zero")
                return a**b
        raise Unreadable(f"{type(n).__name__} is not allowed")  # pragma: no cover

    try:
        return build(node)
    except RecursionError:
        raise Unreadable("nested too deeply") from None


# --- Claims --------------------------------------------------------------------------


@dataclass
class Side:
    """One side of a claim: a target (what the derivation defines) or an expression."""

    text: str
    label: str | None = None  # "df1/dP1x", "f1", "O1x" for a target
    truth: Any = None  # the derivation's expression (intermediates kept)
    expr: Any = None  # the claimed expression (intermediates kept)


@dataclass
class Outcome:
    line: int
    text: str
    status: str  # "correct", "wrong", "unreadable"
    messages: list[str] = field(default_factory=list)
    configurations: set[str] = field(default_factory=set)


def _polish(f: Any, jx: Any, pose: list, fixed: dict, x: Sequence[float],
            steps: int = 3) -> list:
    """The pose ``x`` (a float solution of f = 0) refined to 30 significant digits.

    This Newton polish stays in SymPy on purpose: a claim is judged at a relative
    tolerance of 1e-12 (TOLERANCE), and at a valid configuration a formula that
    differs from the truth by a multiple of a constraint must agree with it, so
    the constraints must vanish far below that.  A float solution leaves them at
    the rounding error of their terms, which cancel (squared lengths of 1e4 and
    more), so a multiple of a constraint could come out near the tolerance.  Each
    step squares the error: three take a float solution to 30 digits.  The float
    solution comes from Newton in floats (the derivation's sampler)."""
    import sympy as sp

    xs = sp.Matrix([sp.Float(float(v), 30) for v in x])
    for _ in range(steps):
        at = {**fixed, **dict(zip(pose, xs, strict=True))}
        xs = (xs - jx.xreplace(at).evalf(30).solve(f.xreplace(at).evalf(30))).evalf(30)
    return list(xs)


class Derivation:
    """One mechanism's derivation (derive/), with what a claim may name."""

    def __init__(self, name: Any) -> None:
        """``name``: a mechanism of derive/mechanisms, or a ``derive.model.Mechanism``."""
        import numpy as np
        import sympy as sp

        from derive import calculus, readable
        from derive.sampling import Sampler

        if isinstance(name, str):
            try:
                module = importlib.import_module(f"derive.mechanisms.{name}")
            except ModuleNotFoundError:
                raise KeyError(name) from None
            mech = module.MECHANISM
        else:
            mech = name
        self.mech = mech
        self.calculus, self.forms = calculus, readable
        self.variables = {q.name: q for q in mech.inputs}
        self.intermediates = {s.symbol.name: s for s in mech.intermediates}
        self.constraints = {c.name: i for i, c in enumerate(mech.constraints)}
        self.symbols = {n: q for n, q in self.variables.items()}
        self.symbols.update({n: s.symbol for n, s in self.intermediates.items()})
        self.diffs = {c.name: readable.differences(c.expr) for c in mech.constraints}
        self._total: dict[str, dict] = {}
        # the configurations: valid ones (rounded as printed) first, then arbitrary ones
        sampler = Sampler(mech)
        rng = np.random.default_rng(20211209)
        self.configurations: list[tuple[str, dict, bool]] = []
        letters = iter("ABCDEFGHIJKLMNOPQRSTUVWXYZ")
        ordered = [q for q in mech.inputs]
        # the loop is closed to 30 digits: Newton steps on the pose in exact arithmetic
        pose = [q for q in mech.pose]
        f = sp.Matrix([calculus.expand_steps(c.expr, mech.intermediates)
                       for c in mech.constraints])
        jx = f.jacobian(pose)
        for _ in range(VALID // 2):
            p = np.round(sampler.random_params(rng), 3)
            q, x = sampler.poses(p, 2, rng)
            q = np.round(q, 3)
            x = sampler.refine(p, q, x)  # Newton in floats, at the joints as printed
            for qi, xi in zip(q, x, strict=True):
                fixed = {s: sp.Float(repr(float(v)), 30) for s, v in
                         zip(ordered, [*p, *qi], strict=False)}
                xs = _polish(f, jx, pose, fixed, xi)
                values = {**fixed, **dict(zip(pose, xs, strict=True))}
                self.configurations.append((next(letters), values, True))
        for _ in range(ARBITRARY):
            p = np.round(sampler.random_params(rng), 3)
            q = np.round(sampler.random_joints(rng, 1)[0], 3)
            x = np.round(rng.uniform(-100, 100, len(mech.pose)), 3)
            values = {s: sp.Float(repr(float(v)), 30) for s, v in
                      zip(ordered, [*p, *q, *x], strict=True)}
            self.configurations.append((next(letters), values, False))
        self._sp = sp

    @property
    def examples(self) -> str:
        """What a claim may be about, with this mechanism's names."""
        c = self.mech.constraints[0].name
        parts = [f"a constraint such as {c}"]
        if self.intermediates:
            parts.append(f"an intermediate such as {next(iter(self.intermediates))}")
        parts.append(f"or a derivative such as d{c}/d{self.mech.params[0].name}")
        return ", ".join(parts)

    @property
    def allowed(self) -> list[str]:
        return sorted(self.symbols) + list(CONSTANTS)

    def target(self, text: str) -> Side | None:
        """The side ``text`` as a target (derivative, constraint, intermediate), or None."""
        m = _DERIVATIVE.match(text)
        name = text.strip()
        if m is not None:
            of, wrt = m.groups()
            if of in self.variables:
                raise Unreadable(f"d{of}/d{wrt}: {of} is an input; only constraints and "
                                 "intermediates are differentiated")
            if of not in self.constraints and of not in self.intermediates:
                near = closest(of, list(self.constraints) + list(self.intermediates))
                raise Unreadable(f"d{of}/d{wrt}: '{of}' is not a constraint or intermediate"
                                 + (f"; did you mean {', '.join(near)}?" if near else ""))
            if wrt in self.intermediates:  # the outer factor of the chain rule
                own = (self.mech.constraints[self.constraints[of]].expr
                       if of in self.constraints else self.intermediates[of].expr)
                return Side(text, f"d{of}/d{wrt}",
                            self._sp.diff(own, self.intermediates[wrt].symbol))
            if wrt not in self.variables:
                near = closest(wrt, list(self.variables) + list(self.intermediates))
                raise Unreadable(f"d{of}/d{wrt}: '{wrt}' is not a parameter, joint or pose "
                                 "coordinate" + (f"; did you mean {', '.join(near)}?"
                                                 if near else ""))
            return Side(text, f"d{of}/d{wrt}", self._derivative(of, wrt))
        if name in self.constraints:
            return Side(text, name, self.mech.constraints[self.constraints[name]].expr)
        if name in self.intermediates:
            return Side(text, name, self.intermediates[name].expr)
        return None

    def _derivative(self, of: str, wrt: str) -> Any:
        var = self.variables[wrt]
        if of in self.constraints:
            return self.calculus.partial(self.mech, self.constraints[of], var).result
        if wrt not in self._total:
            self._total[wrt] = self.calculus.total_derivatives(self.mech.intermediates,
                                                               var)
        return self._total[wrt][self.intermediates[of].symbol]

    def readable(self, side: Side) -> Any:
        """The truth of a target, rewritten in its constraint's squared differences."""
        label = side.label or ""
        name = label.split("/")[0][1:] if "/" in label else label
        return self.forms.readable(side.truth, self.diffs.get(name, []))

    def full(self, expr: Any) -> Any:
        return self.calculus.expand_steps(expr, self.mech.intermediates)

    def value(self, expr: Any, values: dict) -> complex:
        sp = self._sp
        try:
            v = sp.N(expr.xreplace(values), 30)
            return complex(v)
        except (TypeError, ValueError, ZeroDivisionError):
            return complex(math.nan, 0)


def _close(a: complex, b: complex) -> bool:
    if not (math.isfinite(abs(a)) and math.isfinite(abs(b))):
        return False
    return abs(a - b) <= TOLERANCE * max(1.0, abs(a), abs(b))


def _number(v: complex) -> str:
    if not math.isfinite(abs(v)):
        return "undefined"
    if abs(v.imag) > 1e-12 * max(1.0, abs(v.real)):
        return f"{v.real:.6g}{v.imag:+.6g}i"
    return f"{v.real:.6g}"


def _plain(expr: Any, caret: bool) -> str:
    import sympy as sp

    text = sp.sstr(expr)
    return text.replace("**", "^") if caret else text


def check_claim(d: Derivation, number: int, raw: str) -> Outcome:
    text = normalise(raw)
    out = Outcome(number, raw.strip(), "correct")
    if len(text) > MAX_LINE:
        raise Unreadable(f"longer than {MAX_LINE} characters")
    if re.search(r"==|!=|<=|>=", text):
        raise Unreadable("a claim states equalities with a single '='")
    parts = text.split("=")
    if len(parts) < 2:
        raise Unreadable(f"a claim has the form NAME = EXPRESSION (NAME: {d.examples})")
    sides = []
    for part, written in zip(parts, raw.split("="), strict=True):
        if not part.strip():
            raise Unreadable("nothing on one side of '='")
        side = d.target(part)
        if side is None:
            side = Side(part, expr=to_sympy(parse_side(part), d.symbols, list(d.constraints)))
            if side.expr.has(d._sp.zoo, d._sp.nan, d._sp.oo, -d._sp.oo):
                raise Unreadable(f"'{part.strip()}' is undefined (division by zero)")
        side.text = written.strip()
        sides.append(side)
    targets = [s for s in sides if s.label is not None]
    if not targets:
        raise Unreadable(f"no side names what is claimed ({d.examples})")
    reference = targets[0]
    caret = "^" in raw or "²" in raw
    ref_full = d.full(reference.truth)
    ref_values = [d.value(ref_full, vals) for _, vals, _ in d.configurations]
    for side in sides:
        if side is reference:
            continue
        claimed = d.full(side.truth if side.label else side.expr)
        # the counterexample: the valid configuration where the claim is furthest off,
        # else an arbitrary one
        bad, worst = None, (False, -1.0)
        for (letter, vals, valid), true in zip(d.configurations, ref_values, strict=True):
            got = d.value(claimed, vals)
            if not _close(got, true):
                off = abs(got - true) / max(1.0, abs(true)) if math.isfinite(abs(got)) else 1e300
                if (valid, off) > worst:
                    bad, worst = (letter, got, true, valid), (valid, off)
        if bad is None:
            continue
        out.status = "wrong"
        letter, got, true, valid = bad
        if len(sides) > 2:
            out.messages.append(f"wrong side: {side.text}")
        if side.label:
            out.messages.append(f"{side.label} = {_plain(d.readable(side), caret)}")
        out.messages.append(f"correct: {reference.label} = "
                            f"{_plain(d.readable(reference), caret)}")
        note = "" if valid else (" (it agrees at every valid configuration tried: it differs "
                                 "from the truth by a multiple of the constraints)")
        out.messages.append(f"at configuration {letter}: claimed {_number(got)}, "
                            f"true {_number(true)}{note}")
        out.configurations.add(letter)
    return out


def audit_lines(d: Derivation, lines: list[str]) -> list[Outcome]:
    outcomes = []
    for number, raw in enumerate(lines, start=1):
        claim = raw.split("#", 1)[0]
        if not claim.strip():
            continue
        try:
            outcomes.append(check_claim(d, number, claim))
        except Unreadable as exc:
            outcomes.append(Outcome(number, claim.strip(), "unreadable", [str(exc)]))
    return outcomes


def format_report(path: str, d: Derivation, outcomes: list[Outcome]) -> str:
    mech = d.mech
    lines = [f"auditing {path} against the derivation of {mech.name} ({mech.title})", ""]
    tags = {"correct": "correct   ", "wrong": "WRONG     ", "unreadable": "UNREADABLE"}
    used: set[str] = set()
    for o in outcomes:
        lines.append(f"line {o.line:>3}  {tags[o.status]}  {o.text}")
        for m in o.messages:
            lines.append(f"{'':>10}{'':>12}{m}")
        used |= o.configurations
    if used:
        lines += ["", "configurations (at a valid one every loop-closure constraint vanishes;",
                  "poses rounded to 10 digits here):"]
        for letter, vals, valid in d.configurations:
            if letter in used:
                items = [f"{k.name} = {float(v):.10g}" for k, v in vals.items()]
                row = f"  {letter} ({'valid' if valid else 'arbitrary'}):"
                for item in items:  # wrap between items, never inside one
                    if len(row) + len(item) + 2 > 96:
                        lines.append(row + ",")
                        row = "      " + item
                    else:
                        row += (" " if row.endswith(":") else ", ") + item
                lines.append(row)
    counts = {s: sum(o.status == s for o in outcomes) for s in tags}
    lines += ["", f"{len(outcomes)} claims: {counts['correct']} correct, {counts['wrong']} "
              f"wrong, {counts['unreadable']} unreadable"]
    return "\n".join(lines)


def exit_code(outcomes: list[Outcome]) -> int:
    if not outcomes or any(o.status == "unreadable" for o in outcomes):
        return 2
    return 1 if any(o.status == "wrong" for o in outcomes) else 0


# --- Command line ---------------------------------------------------------------------


def _import_derive() -> None:
    """Make ``derive`` importable (from a source checkout), or raise NeedsDerive."""
    try:
        import sympy  # noqa: F401
    except ImportError:
        raise NeedsDerive(INSTALL_HINT) from None
    try:
        importlib.import_module("derive.calculus")
        return
    except ModuleNotFoundError as exc:
        if not (exc.name or "").startswith("derive"):
            raise NeedsDerive(f"{INSTALL_HINT}\n({exc})") from None
    root = Path(__file__).resolve().parents[2]
    if not (root / "derive" / "calculus.py").is_file():
        raise NeedsDerive(INSTALL_HINT)
    sys.path.insert(0, str(root))
    importlib.import_module("derive.calculus")


def _mechanism_name(args: argparse.Namespace, lines: list[str]) -> str:
    if args.mechanism:
        return args.mechanism
    for line in lines:
        m = _MECHANISM.match(line)
        if m:
            return m.group(1)
    from pmcalib.robot import default_robot

    return default_robot().mechanism.name


def cmd_audit(args: argparse.Namespace) -> int:
    try:
        data = Path(args.file).read_bytes()
        text = data.decode("utf-8-sig")  # a byte-order mark is not part of a claim
    except (OSError, UnicodeDecodeError) as exc:
        print(f"pmcalib audit: cannot read {args.file}: {exc}", file=sys.stderr)
        return 2
    lines = text.splitlines()
    try:
        _import_derive()
    except NeedsDerive as exc:
        print(exc, file=sys.stderr)
        return 2
    name = _mechanism_name(args, lines)
    try:
        derivation = Derivation(name)
    except KeyError:
        from pmcalib.mechanisms import available

        print(f"pmcalib audit: unknown mechanism {name!r}; available: "
              f"{', '.join(available())}", file=sys.stderr)
        return 2
    outcomes = audit_lines(derivation, lines)
    print(format_report(args.file, derivation, outcomes))
    if not outcomes:
        print(f"pmcalib audit: {args.file} holds no claims", file=sys.stderr)
    return exit_code(outcomes)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``pmcalib audit`` to the command line."""
    p = subparsers.add_parser(
        "audit", help="check hand-derived formulas against the derivation",
        description="Check each claim in FILE (f1 = ..., df1/dNAME = ..., one per line, "
                    "# comments) against the machine derivation: correct, wrong (with the "
                    "correct expression and a numeric counterexample) or unreadable. "
                    "Exit 0 all correct, 1 some wrong, 2 unreadable file or claim. "
                    'Needs the derive extra: pip install -e ".[derive]".')
    p.add_argument("file", metavar="FILE", help="the claims, one per line")
    p.add_argument("--mechanism", metavar="NAME",
                   help="mechanism to audit against (default: a '# mechanism: NAME' line in "
                        "FILE, else the default robot's)")
    p.set_defaults(func=cmd_audit)
