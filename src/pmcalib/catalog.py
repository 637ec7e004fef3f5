"""``pmcalib mechanisms``: what this installation can calibrate.

Lists every generated mechanism with its parameters, joints, pose
coordinates, how its kinematics is solved (closed form, or Newton's method
from a reference configuration), and the built-in robots that use it.
Nothing here knows any mechanism: everything comes from the generated modules.
"""

from __future__ import annotations

import argparse

from pmcalib.mechanisms import Mechanism, available, mechanism
from pmcalib.robot import builtin_robots, load_robot


def _solved(mech: Mechanism, closed: bool, modes: tuple[str, ...]) -> str:
    if not closed:
        return "Newton's method from the robot's reference configuration"
    if not modes:
        return "closed form (one branch)"
    return f"closed form (branches {', '.join(modes)})"


def describe(mech: Mechanism, robots: list[str]) -> str:
    """A few lines about one mechanism."""
    lines = [
        f"{mech.name}: {mech.title}",
        f"  parameters ({len(mech.params)}): {', '.join(mech.params)}",
        f"  joints: {', '.join(f'{n} [{mech.units[n]}]' for n in mech.joints)}",
        f"  pose: {', '.join(f'{n} [{mech.units[n]}]' for n in mech.pose)}",
        f"  inverse kinematics: "
        f"{_solved(mech, mech.has_inverse_kinematics, mech.working_modes)}",
        f"  forward kinematics: "
        f"{_solved(mech, mech.has_forward_kinematics, mech.assembly_modes)}",
        f"  built-in robots: {', '.join(robots) if robots else 'none'}",
    ]
    return "\n".join(lines)


def robots_by_mechanism() -> dict[str, list[str]]:
    """Built-in robot names per mechanism name."""
    found: dict[str, list[str]] = {name: [] for name in available()}
    for robot in builtin_robots():
        found.setdefault(load_robot(robot).mechanism.name, []).append(robot)
    return found


def cmd_mechanisms(args: argparse.Namespace) -> int:
    robots = robots_by_mechanism()
    names = available()
    if args.names_only:
        print("\n".join(names))
        return 0
    print("\n\n".join(describe(mechanism(n), robots[n]) for n in names))
    print("\nRun one with `pmcalib run --robot NAME`; see generated/NAME.md for its derivation.")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``pmcalib mechanisms`` to the command line."""
    parser = subparsers.add_parser(
        "mechanisms", help="list the mechanisms and built-in robots available",
        description="List every generated mechanism: its parameters, joints and pose, how "
                    "its kinematics is solved, and the built-in robots that use it.")
    parser.add_argument("--names-only", action="store_true",
                        help="print only the mechanism names, one per line")
    parser.set_defaults(func=cmd_mechanisms)
