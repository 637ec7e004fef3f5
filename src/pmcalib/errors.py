"""Exceptions.  Each message names the file, row, column or parameter at fault.

``InputError`` means the input is bad (exit code 2 on the command line), and so
does its kind ``OutputError``, an output path that cannot be written;
``CalibrationError`` means valid data could not be calibrated (exit code 1).
"""

from __future__ import annotations


class PmcalibError(Exception):
    """Base class of every error pmcalib raises on purpose."""

    exit_code = 1


class InputError(PmcalibError, ValueError):
    """A file, argument or array is missing, malformed or inconsistent."""

    exit_code = 2


class OutputError(InputError):
    """An output path cannot be written: a device, FIFO or folder where a file is
    meant, an input of the same command, a folder pmcalib did not write, a folder
    that cannot be written, or another pmcalib writing it (exit code 2)."""


class CalibrationError(PmcalibError):
    """The data are valid but the parameters could not be estimated."""

    exit_code = 1


class DivergedError(CalibrationError):
    """A Gauss-Newton step made the residual grow, or produced non-finite values."""


class RankDeficientError(CalibrationError):
    """The identification Jacobian is rank deficient: the data cannot tell some
    parameters apart.  ``combination`` maps parameter names to the weights of a
    direction in parameter space that leaves the residuals unchanged; ``combinations``
    lists every such direction (a sparse basis of them) when there are several."""

    def __init__(self, message: str, combination: dict[str, float] | None = None,
                 combinations: list[dict[str, float]] | None = None) -> None:
        super().__init__(message)
        self.combination = combination or {}
        self.combinations = combinations or ([self.combination] if combination else [])


class SingularPoseError(InputError):
    """Measured poses at a singularity of the mechanism, where the formulation asked
    for cannot use them.  ``rows`` are their indices in the arrays given;
    ``detail`` says why and what to do (the command line puts file lines first)."""

    def __init__(self, rows: list[int], detail: str) -> None:
        shown = ", ".join(map(str, rows[:10])) + (" …" if len(rows) > 10 else "")
        super().__init__(f"pose row(s) {shown} (counting from 0): {detail}")
        self.rows = list(rows)
        self.detail = detail
