"""Shared test helpers: generated/ made afresh once per session, and random valid
configurations of every generated mechanism."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

import pmcalib
from pmcalib import kinematics
from pmcalib.selection import singularity_margin

MECHANISMS = pmcalib.available()
ROOT = Path(__file__).resolve().parents[1]
#: The hash seed of the session's regeneration, never this process's own; `make generate`,
#: which wrote the committed files, ran under Python's default, a random one.
HASH_SEED = "54321" if os.environ.get("PYTHONHASHSEED") == "12345" else "12345"


class _Regeneration:
    """`python -m pmcalib.derive --out` into a temporary folder, in a subprocess under
    PYTHONHASHSEED=HASH_SEED, started as soon as the collected tests are known to need
    it, so that it runs beside the first tests (it takes seconds)."""

    def __init__(self) -> None:
        self.out = Path(tempfile.mkdtemp(prefix="pmcalib-regenerated-"))
        self.log = tempfile.TemporaryFile("w+")
        env = {**os.environ, "PYTHONHASHSEED": HASH_SEED}
        # one worker: it shares the machine with the tests meanwhile
        command = [sys.executable, "-m", "pmcalib.derive", "--jobs", "1", "--out",
                   str(self.out / "generated")]
        self.process = subprocess.Popen(command, cwd=ROOT, env=env,
                                        stdout=subprocess.DEVNULL, stderr=self.log)

    def result(self) -> Path:
        code = self.process.wait()
        self.log.seek(0)
        assert code == 0, f"python -m pmcalib.derive failed:\n{self.log.read()}"
        return self.out / "generated"

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.log.close()
        shutil.rmtree(self.out, ignore_errors=True)


_REGENERATION: list[_Regeneration] = []


class _Tutorial:
    """The README's tutorial begun in a folder outside the repository: a user's copy of
    examples/3rrr/ (mechanism.py, robot.toml) and `pmcalib derive mechanism.py` in it,
    in a subprocess started with the session (it takes seconds), as _Regeneration."""

    FILES = ("mechanism.py", "robot.toml")

    def __init__(self) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="pmcalib-tutorial-"))
        for name in self.FILES:
            shutil.copy(ROOT / "examples" / "3rrr" / name, self.folder / name)
        self.log = tempfile.TemporaryFile("w+")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "pmcalib", "derive", "mechanism.py"], cwd=self.folder,
            stdout=self.log, stderr=subprocess.STDOUT)

    def result(self) -> tuple[Path, str]:
        code = self.process.wait()
        self.log.seek(0)
        output = self.log.read()
        assert code == 0, f"pmcalib derive mechanism.py failed:\n{output}"
        return self.folder, output

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.log.close()
        shutil.rmtree(self.folder, ignore_errors=True)


_TUTORIAL: list[_Tutorial] = []

#: The hash seed the code is rendered under beside the session's regeneration: a random
#: one, never HASH_SEED (as the tests' own process ran it before, under Python's default).
CODE_SEED = str(random.SystemRandom().choice([s for s in range(1, 2**16)
                                              if str(s) != HASH_SEED]))
_RENDER_CODE = """
import sys
from pathlib import Path
from pmcalib.derive.generate import discover, render_code
mechanisms = discover()
render_code(mechanisms, Path(sys.argv[1]))
render_code(mechanisms, Path(sys.argv[2]), cse=False)
"""


class _Code:
    """derive.generate.render_code for every mechanism, with CSE (into ``cse``) and
    without (into ``plain``), in a subprocess under PYTHONHASHSEED=CODE_SEED started
    with the session as _Regeneration (it takes seconds of SymPy the tests' own process
    need not spend)."""

    def __init__(self) -> None:
        self.out = Path(tempfile.mkdtemp(prefix="pmcalib-code-"))
        self.log = tempfile.TemporaryFile("w+")
        env = {**os.environ, "PYTHONHASHSEED": CODE_SEED}
        self.process = subprocess.Popen(
            [sys.executable, "-c", _RENDER_CODE, str(self.out / "cse"), str(self.out / "plain")],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=self.log)

    def result(self) -> tuple[Path, Path]:
        code = self.process.wait()
        self.log.seek(0)
        assert code == 0, f"render_code failed:\n{self.log.read()}"
        return self.out / "cse", self.out / "plain"

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.log.close()
        shutil.rmtree(self.out, ignore_errors=True)


_CODE: list[_Code] = []


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config,
                                  items: list[pytest.Item]) -> None:
    if any("regenerated" in getattr(item, "fixturenames", ()) for item in items):
        _REGENERATION.append(_Regeneration())
    if any("tutorial" in getattr(item, "fixturenames", ()) for item in items):
        _TUTORIAL.append(_Tutorial())
    if any("rendered_code" in getattr(item, "fixturenames", ()) for item in items):
        _CODE.append(_Code())


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    while _REGENERATION:
        _REGENERATION.pop().close()
    while _TUTORIAL:
        _TUTORIAL.pop().close()
    while _CODE:
        _CODE.pop().close()


@pytest.fixture(scope="session")
def tutorial() -> tuple[Path, str]:
    """(the folder, what `pmcalib derive` printed): a user's folder outside the
    repository after the tutorial's first step (see _Tutorial), once per test run."""
    if not _TUTORIAL:
        _TUTORIAL.append(_Tutorial())
    return _TUTORIAL[0].result()


@pytest.fixture(scope="session")
def regenerated() -> Path:
    """generated/ made afresh, once per test run (see _Regeneration)."""
    if not _REGENERATION:  # collected only afterwards (e.g. by a plugin): start it now
        _REGENERATION.append(_Regeneration())
    return _REGENERATION[0].result()


@pytest.fixture(scope="session")
def rendered_code() -> tuple[Path, Path]:
    """(with CSE, without CSE): the code of every mechanism rendered under
    PYTHONHASHSEED=CODE_SEED (see _Code), once per test run."""
    if not _CODE:
        _CODE.append(_Code())
    return _CODE[0].result()


def perturbed(robot: pmcalib.Robot, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """The robot's nominal parameters moved by up to ~1 mm / 0.02 rad."""
    mech = robot.mechanism
    spread = np.where(mech.angle_mask(mech.params), 0.02, 1.0)
    return robot.nominal + scale * spread * rng.uniform(-1, 1, size=len(spread))


def configurations(name: str, rng: np.random.Generator, n: int = 64, margin: float = 0.1):
    """(p, q, x, assembly): n valid poses of one parameter set, away from singularities.

    Poses are drawn in the robot's workspace, joints come from inverse
    kinematics in its working modes on a perturbed parameter set, and only
    poses that forward kinematics in its assembly mode gives back are kept
    (pmcalib.kinematics: the closed forms, or Newton's method from the robot's
    reference configuration where the mechanism has none); poses closer to a
    singularity than ``margin`` (pmcalib.selection.singularity_margin) are
    dropped.
    """
    robot = pmcalib.load_robot(name)
    p = perturbed(robot, rng)
    lo, hi = robot.workspace[:, 0], robot.workspace[:, 1]
    for draws in (4 * n, 20 * n):  # most workspaces need few draws; the planar ones more
        x0 = rng.uniform(lo, hi, size=(draws, len(lo)))
        q = kinematics.inverse_kinematics(robot, p, x0)
        x = kinematics.forward_kinematics(robot, p, q)
        # keep poses that are in the robot's assembly mode as well as its working modes
        keep = np.isfinite(x).all(axis=1) & (np.abs(x - x0) < 1e-6).all(axis=1)
        q, x = q[keep], x[keep]
        good = singularity_margin(robot, q, x, p) > margin
        q, x = q[good][:n], x[good][:n]
        if len(q) == n:
            break
    assert len(q) >= n // 2, f"{name}: too few valid random configurations"
    return p, q, x, robot.assembly_arg


@pytest.fixture(params=MECHANISMS)
def mech_name(request) -> str:
    return request.param
