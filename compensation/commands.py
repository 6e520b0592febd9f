"""Subcommands of ``ronaf`` beyond ``info``; each is (name, help, add_arguments, run)."""

from __future__ import annotations

import argparse
from pathlib import Path

MM = 1e-3


def _add_plan(p: argparse.ArgumentParser) -> None:
    p.add_argument("shape", nargs="?", default="dummy",
                   help="implant mesh in the implant frame I (STL, OBJ, PLY, 3MF, ...), or 'dummy' for the "
                        "built-in Soundbridge-like body (default)")
    p.add_argument("--units", choices=("mm", "m"), default=None,
                   help="units of the mesh file (default: mm, refusing sizes implausible for mm)")
    p.add_argument("--clearance", type=float, default=0.1, metavar="MM", help="added all round for the implant to fit (default 0.1)")
    p.add_argument("--tool-radius", type=float, default=2.25, metavar="MM", help="ball burr radius (default 2.25)")
    p.add_argument("--stepover", type=float, default=None, metavar="MM",
                   help="distance between concentric passes (default: from the scallop target)")
    p.add_argument("--scallop", type=float, default=0.05, metavar="MM", help="scallop-height target (default 0.05)")
    p.add_argument("--layer-depth", type=float, default=1.0, metavar="MM", help="depth of one sinking layer (default 1.0)")
    p.add_argument("--out", type=Path, default=Path("ronaf-plan"), metavar="DIR", help="plan directory to write (default ./ronaf-plan)")
    p.add_argument("--no-picture", action="store_true", help="skip path.png")
    try:
        from compensation import plan_cli
    except ImportError:  # pragma: no cover
        return
    plan_cli.add_arguments(p)


def _run_plan(args: argparse.Namespace) -> int:
    from compensation import plan_cli

    return plan_cli.run(args)


COMMANDS: list = [
    ("plan", "plan a layered, concentric, force-limited mill path for an implant shape", _add_plan, _run_plan),
]
