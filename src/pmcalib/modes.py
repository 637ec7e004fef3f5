"""The working and assembly modes a robot's measurements show.

A measured pose and its joint readings belong to one branch of each closed form:
the inverse kinematics of the pose, at the nominal parameters, gives back the
measured joints in one working mode (one combination of the signs
``WORKING_MODES``) and the forward kinematics of the joints gives back the pose
in one assembly mode.  :func:`infer` tries every combination at every pose and
lets the poses vote, sign by sign; :func:`contradictions` says where a robot
file's ``[modes]`` disagrees.  A mechanism without a closed form has no signs: its
branch is the reference configuration's, which :func:`reference_row` takes from
the measurements.  Nothing here knows any mechanism.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pmcalib.robot import Robot

#: A sign is decided when at least this share of the poses that tell it agree ...
MAJORITY = 0.8
#: ... and at least this share of all the poses tell it (nominal values far from the
#: robot's make most poses fit no branch well: then the measurements do not decide).
TOLD = 0.5
#: A pose tells a sign when the best fit with the other sign is at least this many times
#: worse (in squared scaled error) than the best with this one.
CLEAR = 4.0


@dataclass(frozen=True)
class SignVote:
    """How the measured poses vote on one branch sign."""

    name: str  # the sign's name in WORKING_MODES or ASSEMBLY_MODES
    kind: str  # "working" or "assembly"
    plus: int  # poses that show +1
    minus: int  # poses that show -1
    poses: int  # poses measured

    @property
    def value(self) -> int | None:
        """The sign the poses show (None: fewer than TOLD of them tell it, or fewer than
        MAJORITY of those agree)."""
        told = self.plus + self.minus
        if told == 0 or told < TOLD * self.poses:
            return None
        if self.plus >= MAJORITY * told:
            return 1
        if self.minus >= MAJORITY * told:
            return -1
        return None

    def text(self) -> str:
        """``s2 = -1 (240 of 244 poses show -1, 0 show +1, 4 tell neither)``."""
        shown = {1: self.plus, -1: self.minus}
        silent = self.poses - self.plus - self.minus
        tail = f", {silent} tell neither" if silent else ""
        if self.value is None:
            return (f"{self.name} undecided ({self.plus} of {self.poses} poses show +1, "
                    f"{self.minus} show -1{tail})")
        v = self.value
        return (f"{self.name} = {v:+d} ({shown[v]} of {self.poses} poses show {v:+d}, "
                f"{shown[-v]} show {-v:+d}{tail})")


@dataclass(frozen=True)
class Finding:
    """The branch signs the measurements show, sign by sign."""

    votes: tuple[SignVote, ...]

    def signs(self, kind: str) -> tuple[SignVote, ...]:
        return tuple(v for v in self.votes if v.kind == kind)

    def modes(self, robot: Robot) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(working, assembly): the measurements' signs, the robot's where they do not
        tell."""
        def pick(kind: str, given: tuple[int, ...]) -> tuple[int, ...]:
            votes = self.signs(kind)
            if not given:
                given = (1,) * len(votes)
            return tuple(g if v.value is None else v.value
                         for v, g in zip(votes, given, strict=True))
        return pick("working", robot.working), pick("assembly", robot.assembly)

    def summary(self) -> str:
        """One line: every sign and its vote."""
        parts = []
        for kind in ("working", "assembly"):
            votes = self.signs(kind)
            if votes:
                parts.append(f"{kind}: " + "; ".join(v.text() for v in votes))
        return "; ".join(parts)

    def as_dict(self, robot: Robot) -> dict:
        working, assembly = self.modes(robot)
        return {"working": list(working), "assembly": list(assembly),
                "votes": {v.name: {"plus": v.plus, "minus": v.minus, "poses": v.poses}
                          for v in self.votes}}


def _scale(bounds: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Per column, the span of its bounds (1 where that is not a positive number)."""
    span = bounds[:, 1] - bounds[:, 0]
    return np.where(np.isfinite(span) & (span > 0), span, 1.0)


def _errors(pred, given, angles: npt.NDArray[np.bool_], scale) -> npt.NDArray[np.float64]:
    """(N,) squared scaled error of each row (angles wrapped; inf where pred is NaN)."""
    d = np.asarray(pred, dtype=np.float64) - given
    d[:, angles] = (d[:, angles] + np.pi) % (2 * np.pi) - np.pi
    cost = ((d / scale) ** 2).sum(axis=1)
    return np.where(np.isfinite(cost), cost, np.inf)


def _vote(names: tuple[str, ...], kind: str, solve, given, angles, scale) -> list[SignVote]:
    if not names:
        return []
    combos = list(itertools.product((1, -1), repeat=len(names)))
    with np.errstate(all="ignore"):
        cost = np.stack([_errors(solve(np.array(c, dtype=np.float64)), given, angles, scale)
                         for c in combos])  # (combos, N)
    votes = []
    for i, name in enumerate(names):
        plus = cost[[k for k, c in enumerate(combos) if c[i] == 1]].min(axis=0)
        minus = cost[[k for k, c in enumerate(combos) if c[i] == -1]].min(axis=0)
        with np.errstate(all="ignore"):
            shows_plus = np.isfinite(plus) & (minus >= CLEAR * plus) & (minus > plus)
            shows_minus = np.isfinite(minus) & (plus >= CLEAR * minus) & (plus > minus)
        votes.append(SignVote(name, kind, int(shows_plus.sum()), int(shows_minus.sum()),
                              len(given)))
    return votes


def infer(robot: Robot, params: npt.ArrayLike, joints: npt.ArrayLike,
          poses: npt.ArrayLike) -> Finding:
    """The branch signs measured ``joints`` and ``poses`` show at the parameters ``params``
    (the nominal ones, say): the inverse kinematics of each pose in every working mode
    against its joints, the forward kinematics of its joints in every assembly mode
    against the pose; errors are scaled by the joint limits and the workspace."""
    mech = robot.mechanism
    p = np.asarray(params, dtype=np.float64)
    q = np.asarray(joints, dtype=np.float64)
    x = np.asarray(poses, dtype=np.float64)
    votes: list[SignVote] = []
    if mech.has_inverse_kinematics:
        votes += _vote(mech.working_modes, "working",
                       lambda s: mech.inverse_kinematics(p, x, s[0] if len(s) == 1 else s), q,
                       mech.angle_mask(mech.joints), _scale(robot.joint_limits))
    if mech.has_forward_kinematics:
        votes += _vote(mech.assembly_modes, "assembly",
                       lambda s: mech.forward_kinematics(p, q, s[0] if len(s) == 1 else s), x,
                       mech.angle_mask(mech.pose), _scale(robot.workspace))
    return Finding(tuple(votes))


def contradictions(robot: Robot, finding: Finding) -> list[str]:
    """Where the robot file's [modes] and the measurements disagree, one phrase each."""
    found = []
    for kind, given in (("working", robot.working), ("assembly", robot.assembly)):
        for vote, g in zip(finding.signs(kind), given, strict=False):
            if vote.value is not None and vote.value != g:
                found.append(f"[modes] {kind} gives {vote.name} = {g:+d}, but "
                             f"{vote.plus if vote.value == 1 else vote.minus} of the "
                             f"{vote.poses} measured poses show {vote.name} = {vote.value:+d}")
    return found


def reference_row(poses: npt.ArrayLike) -> int:
    """The measured pose nearest the middle of them all (the median of each coordinate,
    scaled by its spread): a configuration of the measured branch to be the reference of
    a mechanism without a closed form."""
    x = np.asarray(poses, dtype=np.float64)
    spread = x.std(axis=0)
    spread[spread == 0] = 1.0
    return int(np.argmin((((x - np.median(x, axis=0)) / spread) ** 2).sum(axis=1)))


def _toml_signs(signs: tuple[int, ...]) -> str:
    return str(signs[0]) if len(signs) == 1 else "[" + ", ".join(map(str, signs)) + "]"


def modes_text(working: tuple[int, ...], assembly: tuple[int, ...]) -> str:
    """``working = [1, -1], assembly = -1`` (the [modes] keys a mechanism has)."""
    parts = [f"working = {_toml_signs(working)}"] if working else []
    return ", ".join(parts + ([f"assembly = {_toml_signs(assembly)}"] if assembly else []))


def with_modes(robot: Robot, working: tuple[int, ...], assembly: tuple[int, ...]) -> Robot:
    """The robot in these modes (its file's [modes] too, for a robot file written from it)."""
    from dataclasses import replace

    raw = dict(robot.raw)
    raw["modes"] = dict(raw.get("modes", {}))
    if working:
        raw["modes"]["working"] = list(working) if len(working) > 1 else working[0]
    if assembly:
        raw["modes"]["assembly"] = list(assembly) if len(assembly) > 1 else assembly[0]
    return replace(robot, working=working, assembly=assembly, raw=raw)


def explain(robot: Robot, finding: Finding) -> tuple[list[str], list[str]]:
    """(lines for the terminal, warnings): the modes the measurements show and how they
    stand to the robot file's."""
    if not finding.votes:
        if robot.reference_pose is None and robot.reference_joints is None:
            return [], []
        return [f"modes: {robot.mechanism.name} has no branch signs to read from the "
                "measurements; its branch is that of the robot file's [modes] reference "
                "configuration"], []
    working, assembly = finding.modes(robot)
    decided = [v for v in finding.votes if v.value is not None]
    least = min((max(v.plus, v.minus) for v in decided), default=0)
    poses = finding.votes[0].poses
    lines, warnings = [], []
    undecided = [v for v in finding.votes if v.value is None]
    found = contradictions(robot, finding)
    if found:
        warnings.append(f"{robot.source} contradicts its measurements: {'; '.join(found)}; "
                        f"calibrating with {modes_text(working, assembly)} (correct [modes] "
                        "in the robot file)")
    elif decided:
        lines.append(f"modes: the measurements show {modes_text(working, assembly)} at the "
                     f"nominal parameters, as {robot.source} gives them (each sign shown "
                     f"by at least {least} of the {poses} poses)")
    for v in undecided:
        kept = dict(zip(robot.mechanism.working_modes + robot.mechanism.assembly_modes,
                        robot.working + robot.assembly, strict=False)).get(v.name)
        counts = v.text().split(" undecided ", 1)[1]
        lines.append(f"modes: at the nominal values the measurements do not decide {v.name} "
                     f"{counts}" + (f"; kept the robot file's {v.name} = {kept:+d}"
                                    if kept is not None else ""))
    return lines, warnings


def check_calibrated(robot: Robot, params, joints, poses) -> list[str]:
    """Where the measurements, at the calibrated parameters ``params``, contradict the
    robot's modes: one warning each (the same vote as :func:`infer`, now from values close
    to the robot's, so it decides where the nominal values could not)."""
    found = contradictions(robot, infer(robot, params, joints, poses))
    return [f"at the calibrated parameters, {robot.source}: {f}; correct [modes] in the "
            "robot file" for f in found]
