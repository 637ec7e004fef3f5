"""Command line: ``pmcalib run`` and friends.

Exit codes: 0 success; 2 bad input (usage, unreadable or invalid file);
1 the data could not be calibrated (diverged, rank deficient).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from pmcalib.calibration import calibrate
from pmcalib.errors import PmcalibError
from pmcalib.robot import Robot, default_robot, load_robot
from pmcalib.selection import grid, reachable
from pmcalib.simulation import simulate


def _format_value(robot: Robot, name: str, value: float) -> str:
    return f"{value:.6f}" if robot.mechanism.units[name] == "rad" else f"{value:.4f}"


def parameter_table(robot: Robot, result) -> str:
    mech = robot.mechanism
    head = f"{'parameter':<10} {'unit':<4} {'nominal':>12} {'calibrated':>12}"
    if robot.true is not None:
        head += f" {'true':>12} {'error':>10}"
    lines = [head, "-" * len(head)]
    for i, name in enumerate(mech.params):
        unit = mech.units[name]
        row = (f"{name:<10} {unit:<4} {_format_value(robot, name, robot.nominal[i]):>12} "
               f"{_format_value(robot, name, result.values[i]):>12}")
        if robot.true is not None:
            err = result.values[i] - robot.true[i]
            row += f" {_format_value(robot, name, robot.true[i]):>12} {err:>+10.2e}"
        lines.append(row)
    return "\n".join(lines)


def convergence_table(result) -> str:
    lines = [f"{'iteration':>9} {'|f|':>12} {'|Δd|':>12}"]
    for it in result.history:
        lines.append(f"{it.iteration:>9d} {it.residual_norm:>12.4e} {it.step_norm:>12.4e}")
    lines.append(f"{'final':>9} {result.residual_norm:>12.4e}")
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot) if args.robot else default_robot()
    poses = grid(robot, args.step)
    q, ok = reachable(robot, poses)
    meas = simulate(robot, q[ok], seed=args.seed)
    print(f"robot: {robot.name} ({robot.mechanism.title})")
    print(f"{int(ok.sum())} reachable grid poses at step {args.step:g} mm; "
          f"{len(meas)} measured")
    if len(meas.dropped):
        print(meas.dropped_message())
    result = calibrate(robot.mechanism, robot.nominal, meas.joints, meas.poses)
    print()
    print(parameter_table(robot, result))
    print()
    print(convergence_table(result))
    print(f"\n{'converged' if result.converged else 'did not converge'} after "
          f"{result.iterations} iterations: {result.stop_reason}")
    return 0


#: Modules that add subcommands: each has ``register(subparsers)``, which adds
#: its parser and sets ``func``; heavy imports belong inside ``func``.
COMMAND_MODULES: tuple[str, ...] = ("pmcalib.study",)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pmcalib", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="simulate and calibrate a virtual robot",
                         description="Simulate measurements on a virtual robot and calibrate "
                                     "it from its nominal parameters.")
    run.add_argument("--robot", help="robot TOML file (default: the embedded PR-RR robot)")
    run.add_argument("--step", type=float, default=10.0, help="grid step in mm (default 10)")
    run.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    run.add_argument("--out", help="output folder")
    run.set_defaults(func=cmd_run)
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except PmcalibError as exc:
        print(f"pmcalib: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
