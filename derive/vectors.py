"""Small vector helpers so a mechanism file reads like planar geometry."""

from __future__ import annotations

import sympy as sp

from derive.model import Step, step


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


def _subscript(name: str) -> str:
    """``O1`` -> ``O_{1}`` so that axes append as ``O_{1x}``."""
    head = name.rstrip("0123456789")
    tail = name[len(head):]
    return f"{head}_{{{tail}}}" if tail else head
