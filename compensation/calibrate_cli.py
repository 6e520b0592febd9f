"""``ronaf calibrate ...``: stiffness identification (pivot and registration follow)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from compensation.identify import identify, read_push_csv
from models.io import atomic_write_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    s = sub.add_parser("stiffness", help="identify tool-tip stiffness from push experiments",
                       description="Identify the stiffness at the burr from pushes against a rigid obstacle. FILE is CSV "
                                   "with columns fx,fy,fz (N) and dx,dy,dz (m), tool frame, one row per push; optional "
                                   "q1..q6 (rad) per row allow the pose-dependent joint model (needs several poses).")
    s.add_argument("file", type=Path, metavar="FILE", help="push data (CSV)")
    s.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the identified model")
    s.set_defaults(_calibrate=_stiffness)


def run(args: argparse.Namespace) -> int:
    return args._calibrate(args)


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
    for n in ident.notes:
        print(f"note            {n}", file=sys.stderr)
    atomic_write_text(args.out, json.dumps(ident.to_json(), indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0
