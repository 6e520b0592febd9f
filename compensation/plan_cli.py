"""``ronaf plan``: implant shape -> path -> force-limited timing -> plan directory."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from compensation import __version__
from planner.cavity import load_shape, soundbridge_dummy
from planner.feeds import FeedParams
from planner.plan import PathParams, params_dict, path_picture, plan_path, write_plan_dir
from planner.path import KINDS
from planner.timing import TimingParams
from planner.trajectory import time_path

MM = 1e-3


def add_arguments(p: argparse.ArgumentParser) -> None:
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
    p.add_argument("--force-limit", type=float, default=30.0, metavar="N", help="cutting force limit (default 30 N)")
    p.add_argument("--plunge-force-limit", type=float, default=15.0, metavar="N", help="force limit while sinking (default 15 N)")
    p.add_argument("--v-max", type=float, default=5.0, metavar="MM_S", help="largest cutting feed (default 5 mm/s)")
    p.add_argument("--material", choices=("bone", "oak"), default="bone", help="cutting-force preset (default bone)")
    p.add_argument("--dt", type=float, default=0.004, metavar="S", help="controller period (default 0.004 s)")


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.shape == "dummy":
        mesh, source = soundbridge_dummy(), "built-in Soundbridge-like dummy"
    else:
        mesh, source = load_shape(args.shape, args.units), str(args.shape)
    pp = PathParams(
        tool_radius=args.tool_radius * MM, clearance=args.clearance * MM,
        stepover=None if args.stepover is None else args.stepover * MM, scallop=args.scallop * MM,
        layer_depth=args.layer_depth * MM,
    )
    fp = FeedParams(force_limit=args.force_limit, plunge_force_limit=args.plunge_force_limit, v_max=args.v_max * MM,
                    material=args.material)
    tp = TimingParams(dt=args.dt)
    path, rep = plan_path(mesh, pp)
    print(f"path      {rep.layers} layers, {rep.levels} levels, {len(path)} vertices, "
          f"{path.length() * 1e3:.0f} mm ({rep.compute_s:.2f} s)", file=sys.stderr)
    traj = time_path(path, pp.tool_radius, fp, tp)
    fmag = np.linalg.norm(traj.force, axis=1)
    print(f"timing    {len(traj.t)} setpoints at {tp.dt * 1e3:g} ms, milling time {traj.duration:.1f} s, "
          f"max predicted |F| {fmag.max():.1f} N ({traj.compute_s:.2f} s)", file=sys.stderr)
    rows = {
        "t": traj.t, "x": traj.position[:, 0], "y": traj.position[:, 1], "z": traj.position[:, 2],
        "fx": traj.force[:, 0], "fy": traj.force[:, 1], "fz": traj.force[:, 2], "v": traj.v,
        "kind": np.array([KINDS[k] for k in traj.kind]), "layer": traj.layer,
    }
    fmt = {k: ".9g" for k in ("x", "y", "z", "v")} | {k: ".5g" for k in ("fx", "fy", "fz")} | {"t": ".3f"}
    meta = {
        "ronaf_version": __version__,
        "shape": source,
        "frame": "I (implant): origin on the bone surface, z out of the bone",
        "units": {"length": "m", "time": "s", "force": "N", "speed": "m/s"},
        "columns": {"t": "s", "x,y,z": "planned burr centre T in I [m]", "fx,fy,fz": "predicted force on the tool in I [N]",
                    "v": "path speed [m/s]", "kind": "/".join(KINDS), "layer": "0-based, 0 = top"},
        "tool": {"type": "spherical burr", "radius": pp.tool_radius},
        "path": params_dict(pp) | {"layers": rep.layers, "levels": rep.levels, "length_m": rep.length_m,
                                   "unreachable_area_mm2": rep.unreachable_area_mm2, "warnings": rep.warnings},
        "dt": tp.dt,
        "force_limit": fp.force_limit,
        "plunge_force_limit": fp.plunge_force_limit,
        "material": fp.material,
        "limits": {"v_max": fp.v_max, "a_max": tp.a_max, "j_max": tp.j_max, "v_min": fp.v_min,
                   "v_plunge_max": fp.v_plunge_max, "v_air": fp.v_air, "corner_deg": tp.corner_deg},
        "milling_time_s": traj.duration,
        "max_predicted_force_n": float(fmag.max()),
    }
    pic = None if args.no_picture else path_picture(path, f"{source}: {rep.layers} layers")
    out = write_plan_dir(args.out, rows, meta, pic, fmt)
    print(f"wrote     {out}/plan.csv, plan.json{'' if pic is None else ', path.png'} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0
