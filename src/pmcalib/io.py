"""Reading and writing pmcalib's files: CSV tables, JSON results, atomic writes.

Every write goes to a temporary file in the target's folder and is renamed into
place, so a failed run never leaves a half-written file; a write never replaces
a file the same command read.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pmcalib.errors import InputError


@dataclass(frozen=True)
class Table:
    """Numeric columns read from a CSV file, with the file line of each row."""

    path: Path
    columns: dict[str, npt.NDArray[np.float64]]
    lines: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.lines)

    def stack(self, names: Sequence[str]) -> npt.NDArray[np.float64]:
        if not names:
            return np.zeros((len(self), 0))
        return np.column_stack([self.columns[n] for n in names])


def read_table(path: str | Path, required: Sequence[str], optional: Sequence[str] = (),
               *, what: str = "table", min_rows: int = 1) -> Table:
    """Read a CSV with a header naming its columns; ``#`` starts a comment.

    Every column must be in ``required`` or ``optional`` and every required one
    present; every value must be a finite number.  Errors name the file, the
    line and the column.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read {what} file ({exc})") from None
    header: list[str] | None = None
    header_line = 0
    values: list[list[float]] = []
    lines: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header, header_line = cells, number
            _check_header(path, number, header, required, optional)
            continue
        if len(cells) != len(header):
            raise InputError(f"{path}: line {number} has {len(cells)} values but the header "
                             f"(line {header_line}) names {len(header)} columns")
        row = []
        for name, cell in zip(header, cells, strict=True):
            try:
                value = float(cell)
            except ValueError:
                raise InputError(f"{path}: line {number}, column {name}: {cell!r} is not a "
                                 "number") from None
            if not math.isfinite(value):
                raise InputError(f"{path}: line {number}, column {name}: {cell!r} is not a "
                                 "finite number")
            row.append(value)
        values.append(row)
        lines.append(number)
    if header is None:
        raise InputError(f"{path}: {what} file is empty (expected a header naming the "
                         f"columns {', '.join(required)})")
    if len(values) < min_rows:
        raise InputError(f"{path}: {len(values)} data row(s); need at least {min_rows}")
    data = np.array(values, dtype=np.float64).reshape(len(values), len(header))
    return Table(path, {n: data[:, i] for i, n in enumerate(header)}, np.array(lines))


def _check_header(path: Path, number: int, header: list[str], required: Sequence[str],
                  optional: Sequence[str]) -> None:
    allowed = list(required) + list(optional)
    for name in header:
        if name not in allowed:
            raise InputError(f"{path}: line {number}: unknown column {name!r}; expected "
                             f"{', '.join(allowed)}")
    seen = set()
    for name in header:
        if name in seen:
            raise InputError(f"{path}: line {number}: column {name!r} appears twice")
        seen.add(name)
    for name in required:
        if name not in header:
            raise InputError(f"{path}: line {number}: missing column {name!r} (the header "
                             f"must name {', '.join(required)})")


def format_csv(header: Sequence[str], rows: npt.ArrayLike,
               comments: Iterable[str] = ()) -> str:
    """CSV text with ``#`` comment lines first; numbers printed to full precision."""
    out = [f"# {c}" if c else "#" for c in comments]
    out.append(",".join(header))
    for row in np.asarray(rows, dtype=np.float64).reshape(-1, len(header)):
        out.append(",".join(repr(float(v)) for v in row))
    return "\n".join(out) + "\n"


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_json(data: dict) -> str:
    return json.dumps(_jsonable(data), indent=2, ensure_ascii=False) + "\n"


def read_json(path: str | Path, what: str = "result") -> dict:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read {what} file ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: {what} file must hold a JSON object")
    return data


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode("utf-8") if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def refuse_overwrite(out: str | Path, *inputs: str | Path | None) -> None:
    """An output must never replace one of the command's input files."""
    target = Path(out).resolve()
    for source in inputs:
        if source is not None and Path(source).exists() and Path(source).resolve() == target:
            raise InputError(f"{out}: refusing to overwrite an input file; choose another "
                             "output path")


class OutputFolder:
    """Collects a run's files and puts them in place only when all are ready.

    ``add(name, data)`` keeps the content in memory; ``commit()`` writes each
    file atomically into the folder.  If the run fails before ``commit``,
    nothing is written.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if self.folder.exists() and not self.folder.is_dir():
            raise InputError(f"{self.folder}: output path exists and is not a folder")
        self.files: dict[str, str | bytes] = {}

    def add(self, name: str, data: str | bytes) -> None:
        self.files[name] = data

    def commit(self) -> list[Path]:
        return [atomic_write(self.folder / name, data) for name, data in self.files.items()]


def named_values(option: str, text: str, names: tuple[str, ...], kind: str,
                 ) -> dict[str, float]:
    """{name: value} from ``NAME=STD[,NAME=STD]``, each name one of ``names``, each
    value a non-negative number; the error names the option and the bad part."""
    values: dict[str, float] = {}
    for part in text.split(","):
        name, eq, value = (t.strip() for t in part.partition("="))
        if not eq:
            raise InputError(f"{option}: {part.strip()!r} is not NAME=STD")
        if name not in names:
            raise InputError(f"{option}: unknown {kind} {name!r} ({kind}s: "
                             f"{', '.join(names)})")
        try:
            number = float(value)
        except ValueError:
            raise InputError(f"{option}: {part.strip()!r} is not NAME=STD") from None
        if not (np.isfinite(number) and number >= 0):
            raise InputError(f"{option}: {name} = {value} must be a non-negative number")
        values[name] = number
    return values
