"""``ronaf calibrate ...``: stiffness identification and pivot calibration."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ronaf.compensation.calibration.identify import identify, read_push_csv
from ronaf.models.io import atomic_write_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    s = sub.add_parser("stiffness", help="identify tool-tip stiffness from push experiments",
                       description="Identify the stiffness at the burr from pushes against a rigid obstacle. FILE is CSV "
                                   "with columns fx,fy,fz (N) and dx,dy,dz (m), tool frame, one row per push; optional "
                                   "q1..q6 (rad) per row allow the pose-dependent joint model (needs several poses).")
    s.add_argument("file", type=Path, metavar="FILE", help="push data (CSV)")
    s.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the identified model")
    s.set_defaults(_calibrate=_stiffness)
    pv = sub.add_parser("pivot", help="tip offset of a pointer or tool marker by pivoting",
                        description="Pivot calibration: the tip offset in the marker frame and the pivot point in the "
                                    "tracker frame. FILE holds tracker poses of the marker: one per line as 16 numbers "
                                    "(row-major 4x4), or stacked 4x4 blocks, or CSV of either.")
    pv.add_argument("file", type=Path, metavar="FILE", help="marker poses")
    pv.add_argument("--units", choices=("mm", "m"), default="mm", help="translation units in FILE (default mm)")
    pv.add_argument("--method", choices=("mls", "mls-refined", "algebraic"), default="algebraic",
                    help="algebraic ([R | -I] least squares, default: the most accurate in benchmarks/README.md), "
                         "mls (the paper's Modified Least Squares sphere fit) or mls-refined (MLS + geometric refinement)")
    pv.add_argument("--no-robust", action="store_true", help="keep every pose (default: reject outliers and count them)")
    pv.add_argument("--min-spread", type=float, default=15.0, metavar="DEG", help="least rotation about two axes (default 15)")
    pv.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the result")
    pv.set_defaults(_calibrate=_pivot)


def run(args: argparse.Namespace) -> int:
    return args._calibrate(args)


def _pivot(args: argparse.Namespace) -> int:
    from ronaf.compensation.calibration.files import read_poses
    from ronaf.compensation.calibration.pivot import pivot_calibration

    X = read_poses(args.file, args.units)
    res = pivot_calibration(X, args.method, robust=not args.no_robust, min_spread_deg=args.min_spread)
    mm = 1e3
    print(f"poses           {res.n_poses} used, {res.n_outliers} rejected as outliers, spread {res.angular_spread_deg:.1f} deg")
    print("tip offset      " + " ".join(f"{v * mm:9.3f}" for v in res.tip_offset) + f" mm (marker frame), |t| {res.radius * mm:.3f} mm")
    print("pivot point     " + " ".join(f"{v * mm:9.3f}" for v in res.pivot_point) + " mm (tracker frame)")
    print(f"RMS error       {res.rms_error * mm:.3f} mm (RMS of the tip spread)   centre std error "
          + " ".join(f"{v * mm:.3f}" for v in res.centre_std_error) + " mm")
    print(f"quality         {res.quality} ({res.method})")
    atomic_write_text(args.out, json.dumps(res.to_json(), indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0


def _stiffness(args: argparse.Namespace) -> int:
    data = read_push_csv(args.file)
    ident = identify(data)
    k = ident.k / 1e3
    print(f"samples         {ident.n}" + (f" from {len(np.unique(np.round(data.q, 6), axis=0))} poses" if data.q is not None else ""))
    print(f"diagonal k      kx {k[0]:.2f}  ky {k[1]:.2f}  kz {k[2]:.2f} N/mm (tool frame)   RMS residual {ident.rms_residual_diag * 1e3:.4f} mm")
    print("matrix C        " + "  ".join("[" + " ".join(f"{v * 1e3:8.5f}" for v in row) + "]" for row in ident.C) + " mm/N")
    print(f"                R^2 {' '.join(f'{v:.4f}' for v in ident.r2)}   RMS residual {ident.rms_residual * 1e3:.4f} mm")
    if ident.kq is not None:
        kq = " ".join("rigid" if not np.isfinite(v) else f"{v / 1e3:.1f}" for v in ident.kq)
        print(f"joint kq        {kq} kN m/rad; tool {' '.join(f'{v / 1e3:.2f}' for v in ident.tool_k)} N/mm")
        print(f"                R^2 {' '.join(f'{v:.4f}' for v in ident.r2_joint)}   RMS residual {ident.rms_residual_joint * 1e3:.4f} mm")
    print(f"linearity       {ident.linearity * 100:.2f} % of the displacement only a quadratic term explains")
    model, why = ident.choice
    print(f"use             --compensation {model}: {why}")
    for n in ident.notes:
        print(f"note            {n}", file=sys.stderr)
    atomic_write_text(args.out, json.dumps(ident.to_json(), indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0
