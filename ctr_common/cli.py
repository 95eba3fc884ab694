"""The ``ctr`` command line: one sub-command per job, each a small function registered below.

Errors in what the user gave (a bad robot file, a malformed joint vector, ...) end the command
with exit status 2 and one line naming the problem; nothing is commanded.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from ctr_common.robot import Robot, RobotFileError

Command = Callable[[argparse.Namespace], int]
_COMMANDS: dict[str, tuple[Command, Callable[[argparse.ArgumentParser], None], str]] = {}


def command(name: str, help_text: str, configure: Callable[[argparse.ArgumentParser], None]):
    """Register a sub-command: ``configure`` adds its arguments, the function runs it."""

    def deco(fn: Command) -> Command:
        _COMMANDS[name] = (fn, configure, help_text)
        return fn

    return deco


def load_robot(path: str | None) -> Robot:
    return Robot.default() if path is None else Robot.from_toml(path)


# ---------------------------------------------------------------------------- fk
def _fk_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--q", nargs="+", type=float, required=True, metavar="Q",
                   help="joint values beta_1..n (m) then alpha_1..n (rad)")
    p.add_argument("--force", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("FX", "FY", "FZ"), help="tip force in N, world frame")
    p.add_argument("--robot", default=None, help="robot design TOML (default: khadem2019)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


@command("fk", "forward kinematics: equilibrium shape and tip of one configuration", _fk_args)
def _fk(args: argparse.Namespace) -> int:
    from ctr_common.mechanics import Model

    robot = load_robot(args.robot)
    sol = Model(robot).solve(args.q, args.force)
    if args.json:
        print(json.dumps(sol.summary(), indent=2))
    else:
        if sol.converged:
            x, y, z = (1e3 * sol.tip).tolist()
            print(f"tip       [{x:9.4f} {y:9.4f} {z:9.4f}] mm")
            print(f"converged yes ({sol.iterations} Newton iterations, residual "
                  f"{sol.residual:.1e} 1/m)")
            print(f"margin    {sol.margin:.4f}  (1 = aligned; -> 0 at a snap)")
            print(f"energy    {sol.energy:.6f} J elastic, {sol.potential:.6f} J with the load")
        else:
            print(f"converged no: {sol.reason}")
    return 0 if sol.converged else 1


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_fn, configure, help_text) in sorted(_COMMANDS.items()):
        configure(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    fn = _COMMANDS[args.command][0]
    try:
        return fn(args)
    except (RobotFileError, ValueError) as exc:
        print(f"ctr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ctr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
