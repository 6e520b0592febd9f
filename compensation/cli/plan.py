"""``ronaf plan``: implant shape -> path -> force-limited timing -> plan directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from ronaf.compensation.calibration.files import COMPENSATIONS
from ronaf.compensation.precomp.job import PlanJob, make_plan_dir, progress_lines


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("shape", nargs="?", default="dummy",
                   help="implant mesh in the implant frame I (STL, OBJ, PLY, 3MF, ...), or 'dummy' for the "
                        "built-in Soundbridge-like body (default)")
    p.add_argument("--units", choices=("mm", "m"), default=None,
                   help="units of the mesh file (default: mm, refusing sizes implausible for mm)")
    p.add_argument("--clearance", dest="clearance_mm", type=float, default=0.1, metavar="MM",
                   help="added all round for the implant to fit (default 0.1)")
    p.add_argument("--tool-radius", dest="tool_radius_mm", type=float, default=2.25, metavar="MM",
                   help="ball burr radius (default 2.25)")
    p.add_argument("--stepover", dest="stepover_mm", type=float, default=None, metavar="MM",
                   help="distance between concentric passes (default: from the scallop target)")
    p.add_argument("--scallop", dest="scallop_mm", type=float, default=0.05, metavar="MM",
                   help="scallop-height target (default 0.05)")
    p.add_argument("--layer-depth", dest="layer_depth_mm", type=float, default=1.0, metavar="MM",
                   help="depth of one sinking layer (default 1.0)")
    p.add_argument("--entry", choices=("plunge", "ramp"), default="plunge",
                   help="how the levels below the first are entered from the level above: plunge straight down "
                        "(default), or ramp down along the level's first ring (a helix about the centre; the ball's "
                        "tip, which barely cuts, meets the new layer moving sideways); see the README for what it "
                        "measured")
    p.add_argument("--ramp-slope", type=float, default=0.3, metavar="DZ_PER_LENGTH",
                   help="with --entry ramp: depth per length travelled (default 0.3, about 17 degrees); the ramp "
                        "keeps the plunge's force limit and its rate of descent")
    p.add_argument("--out", type=Path, default=Path("ronaf-plan"), metavar="DIR",
                   help="plan directory to write (default ./ronaf-plan)")
    p.add_argument("--no-picture", action="store_true", help="skip path.png")
    p.add_argument("--force-limit", type=float, default=30.0, metavar="N", help="cutting force limit (default 30 N)")
    p.add_argument("--plunge-force-limit", type=float, default=15.0, metavar="N", help="force limit while sinking (default 15 N)")
    p.add_argument("--v-max", dest="v_max_mm_s", type=float, default=5.0, metavar="MM_S",
                   help="largest cutting feed (default 5 mm/s)")
    p.add_argument("--material", choices=("bone", "oak"), default="bone", help="cutting-force preset (default bone)")
    p.add_argument("--turn-rate", type=float, default=4.0, metavar="RAD_S",
                   help="on curves, the feed direction (and the cutting force) turns at most this fast (default 4 rad/s; "
                        "the arm's force lags the feed by about 0.1 s)")
    p.add_argument("--force-smoothing-ms", type=float, default=20.0, metavar="MS",
                   help="smooth the predicted force along time (Gaussian sigma, default 20 ms; 0: off) so the "
                        "pre-compensated command does not jump where the force turns at a corner stop")
    p.add_argument("--lead-fade", type=float, default=0.75, metavar="X",
                   help="where the predicted force falls (a breakout into a cavity milled before, a ring's end, a "
                        "corner's stop), fade the pre-compensation's lead down to it over this many times its own "
                        "expected deflection ahead, so the burr has no lead left to spring past the bed when the force "
                        "goes (default 0.75; 0: off)")
    p.add_argument("--dt", type=float, default=0.004, metavar="S", help="controller period (default 0.004 s)")
    p.add_argument("--compensation", choices=COMPENSATIONS, default="joint",
                   help="deflection model the commands are pre-compensated with (default joint: pose-dependent "
                        "joint stiffness; paper: the paper's diagonal; matrix: full 3x3 in the tool frame)")
    p.add_argument("--stiffness", type=Path, default=None, metavar="FILE.json",
                   help="identified stiffness from 'ronaf calibrate stiffness' (default: the RX90 defaults)")
    p.add_argument("--placement", type=Path, default=None, metavar="FILE",
                   help="X_WI, the implant frame in the robot base frame (JSON with X_WI, or 16 numbers in m); "
                        "default: the nominal milling pose")


def job_from_args(args: argparse.Namespace) -> PlanJob:
    """The plan job of the parsed flags (the flags are PlanJob's options)."""
    opts = {f: getattr(args, f) for f in PlanJob.__dataclass_fields__ if f != "extra_meta" and hasattr(args, f)}
    return PlanJob.from_options(opts, "ronaf plan")


def run(args: argparse.Namespace) -> int:
    job = job_from_args(args)
    if job.placement is not None:  # a wrong file refused before the planning, not after it
        from ronaf.compensation.calibration.files import read_placement

        read_placement(job.placement)
    make_plan_dir(job, args.out, picture=not args.no_picture, progress=progress_lines("pre-compensating"))
    return 0
