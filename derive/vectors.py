"""Small vector helpers so a mechanism file reads like planar geometry.

Besides points and distances, the two constructions planar mechanisms keep
meeting: where two circles cross (the forward kinematics of two legs that end in
one point) and the angle a two-link arm needs to reach a point (the inverse
kinematics of one leg).  Each names its intermediate steps in a :class:`Loop`,
so the derivation document shows them.
"""

from __future__ import annotations

import sympy as sp

from .model import Step, step


def unit(angle: sp.Expr) -> sp.Matrix:
    """The unit vector (cos angle, sin angle)."""
    return sp.Matrix([sp.cos(angle), sp.sin(angle)])


def rotate(angle: sp.Expr, v: sp.Matrix) -> sp.Matrix:
    """``v`` turned counter-clockwise by ``angle``."""
    c, s = sp.cos(angle), sp.sin(angle)
    return sp.Matrix([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def norm2(v: sp.Matrix) -> sp.Expr:
    """Squared Euclidean length ``v·v``."""
    return v.dot(v)


class Loop:
    """Collects named intermediate quantities in the order they are defined.

    ``point("O1", expr)`` declares the symbols ``O1x``, ``O1y`` defined by the
    2-vector ``expr`` and returns them as a vector, so later equations are
    written in terms of the named point, as in hand-written notes.
    """

    def __init__(self, reuse: Loop | None = None) -> None:
        self._steps: list[Step] = list(reuse.steps) if reuse is not None else []

    @property
    def steps(self) -> tuple[Step, ...]:
        return tuple(self._steps)

    def point(self, name: str, expr: sp.Matrix, comment: str,
              latex: str | None = None) -> sp.Matrix:
        base = latex if latex is not None else _subscript(name)
        symbols = []
        for axis, value in zip("xy", expr, strict=True):
            latex_axis = f"{base[:-1]}{axis}}}" if base.endswith("}") else f"{base}_{axis}"
            s = step(f"{name}{axis}", value, f"{comment} ({axis})", latex_axis)
            self._steps.append(s)
            symbols.append(s.symbol)
        return sp.Matrix(symbols)

    def scalar(self, name: str, expr: sp.Expr, comment: str,
               latex: str | None = None) -> sp.Symbol:
        s = step(name, expr, comment, latex)
        self._steps.append(s)
        return s.symbol


def circle_intersection(loop: Loop, c1: sp.Matrix, r1: sp.Expr, c2: sp.Matrix, r2: sp.Expr,
                        side: sp.Expr) -> sp.Matrix:
    """The point ``r1`` from ``c1`` and ``r2`` from ``c2``, on the side ``side`` (±1).

    With D = |c2 − c1|, the foot of the point on the line c1c2 lies
    e = (r1² − r2² + D²)/(2D) from c1 (law of cosines), and the point lies
    h = sqrt(r1² − e²) off that line, on the side ``side``: the sign of the
    z-component of (c2 − c1) × (point − c1), which equals side·h·D.  The steps
    dx, dy (c1→c2), D, e and h are named in ``loop``; where the circles do not
    meet, h is imaginary.
    """
    a, b = _label(c1), _label(c2)
    dx = loop.scalar("dx", c2[0] - c1[0], f"x component of {a}→{b}", r"\Delta_x")
    dy = loop.scalar("dy", c2[1] - c1[1], f"y component of {a}→{b}", r"\Delta_y")
    D = loop.scalar("D", sp.sqrt(dx**2 + dy**2), f"distance between {a} and {b}")
    e = loop.scalar("e", (r1**2 - r2**2 + D**2) / (2 * D),
                    f"distance from {a} to the foot of the point on the line {a}{b}")
    h = loop.scalar("h", sp.sqrt(r1**2 - e**2), f"height of the point above the line {a}{b}")
    # c1 + e·(c2 − c1)/D + side·h·perp(c2 − c1)/D,  perp(u) = (−u_y, u_x)
    return sp.Matrix([c1[0] + (e * dx - side * h * dy) / D,
                      c1[1] + (e * dy + side * h * dx) / D])


def two_link_angle(loop: Loop, base: sp.Matrix, target: sp.Matrix, proximal: sp.Expr,
                   distal: sp.Expr, elbow: sp.Expr, *, distance: str = "r",
                   latex: str | None = None) -> sp.Expr:
    """The direction of the proximal link of a two-link arm at ``base`` reaching ``target``.

    In the triangle base, elbow, target the sides are ``proximal``, ``distal``
    and r = |target − base|, so the law of cosines gives the angle at the base
    between base→target and the proximal link; ``elbow`` (±1) picks the side
    the elbow is on.  r is named ``distance`` in ``loop``; out of reach, the
    arccos argument leaves [−1, 1].
    """
    v = target - base
    r = loop.scalar(distance, sp.sqrt(norm2(v)),
                    f"distance from {_label(base)} to {_label(target)}", latex)
    return (sp.atan2(v[1], v[0])
            + elbow * sp.acos((proximal**2 + r**2 - distal**2) / (2 * proximal * r)))


def _label(v: sp.Matrix) -> str:
    """``P2`` for the vector (P2x, P2y), else its entries: a name for comments."""
    names = [getattr(e, "name", "") for e in v]
    head = names[0][:-1]
    if head and all(n == head + axis for n, axis in zip(names, "xyz", strict=False)):
        return head
    return "(" + ", ".join(sp.sstr(e) for e in v) + ")"


def _subscript(name: str) -> str:
    """``O1`` -> ``O_{1}`` so that axes append as ``O_{1x}``."""
    head = name.rstrip("0123456789")
    tail = name[len(head):]
    return f"{head}_{{{tail}}}" if tail else head
