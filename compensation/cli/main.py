"""The ``ronaf`` command: one entry point, one subcommand per job.

Subcommands import their modules lazily so that ``ronaf --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from ronaf.models.errors import RonafError

DESCRIPTION = """\
ronaf plans, pre-compensates and streams the mill path of a surgical robot that cuts an implant
bed in bone (reference: Staeubli RX90, JR3 F/T sensor, NDI tracker, 4.5 mm spherical burr).
Lengths on the command line are in millimetres unless a flag says otherwise; files inside are SI."""


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from ronaf.models.robot import Robot
    from ronaf.models.stiffness import JointStiffness, to_tool_frame

    robot = Robot()
    q = robot.nominal_q
    X = robot.X_WT(q)
    C_T = to_tool_frame(JointStiffness().compliance_W(robot, q), X[:3, :3])
    cond = robot.conditioning(q)
    print("robot           Staeubli RX90 (models/rx90.urdf)")
    print(f"tool            burr radius {robot.tool.burr_radius * 1e3:.2f} mm, sensor->burr "
          f"{robot.tool.sensor_to_tip * 1e3:.1f} mm")
    print("nominal q [deg] " + " ".join(f"{v:7.2f}" for v in np.rad2deg(q)))
    print("nominal p_WT    " + " ".join(f"{v * 1e3:7.1f}" for v in X[:3, 3]) + "  mm")
    print(f"conditioning    cond(Jv) {cond['cond_Jv']:.2f}, cond(J) {cond['cond_J']:.2f} (angular rows x 0.1 m)")
    print("stiffness T     " + " ".join(f"k{a} {1e-3 / C_T[i, i]:6.2f}" for i, a in enumerate("xyz")) + "  N/mm (true sim arm)")
    return 0


Command = tuple[str, str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def _commands() -> list[Command]:
    from ronaf.compensation.cli import registry as commands

    return [("info", "show the robot, tool and nominal milling pose", lambda p: None, _cmd_info), *commands.COMMANDS]


def _chosen(argv: Sequence[str], names: set[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if any."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in names else None
    return None


class _Version(argparse.Action):
    """--version: the version read only when asked for (``ronaf.__version__`` reads the package's metadata)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        import ronaf

        print(f"ronaf {ronaf.__version__}")
        parser.exit()


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The command line's parser. With ``argv``, only the subcommand it names gets its arguments (its
    module imported): ``ronaf --version`` and ``ronaf --help`` import none of them. Without, all do."""
    parser = argparse.ArgumentParser(prog="ronaf", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_Version, nargs=0, help="show ronaf's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands = _commands()
    chosen = None if argv is None else _chosen(argv, {c[0] for c in commands})
    for name, help_text, add_args, run in commands:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if argv is None or name == chosen:
            add_args(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except RonafError as e:
        print(f"ronaf {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into head: not an error of ours
        sys.stdout = open("/dev/null", "w")  # noqa: SIM115 - keep the interpreter from complaining at exit
        return 0
    except KeyboardInterrupt:
        print(f"ronaf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
