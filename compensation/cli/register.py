"""``ronaf register``: paired-point registration from a CSV of corresponding points."""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

import numpy as np

from ronaf.compensation.calibration.registration import assess, paired_point
from ronaf.models.errors import FileFormatError
from ronaf.models.io import atomic_write_text

MM = 1e-3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Rigid registration from corresponding points. FILE is CSV with columns x_A,y_A,z_A,x_B,y_B,z_B where A and B "
        "are frame letters (W robot base, O tracker, I implant, ...): e.g. x_W,y_W,z_W,x_I,y_I,z_I for landmarks "
        "pointed in the robot frame and their planned positions in the implant frame. Writes X_AB (e.g. X_WI, the "
        "placement 'ronaf plan --placement' reads) with the FRE and the expected TRE at the B origin, and refuses "
        "a no-go result unless --force.")
    p.add_argument("file", type=Path, metavar="FILE", help="point pairs (CSV)")
    p.add_argument("--units", choices=("mm", "m"), default="mm", help="coordinates in FILE (default mm)")
    p.add_argument("--fle", type=float, default=0.35, metavar="MM", help="fiducial localisation error, RMS (default 0.35, NDI Polaris)")
    p.add_argument("--max-fre", type=float, default=1.0, metavar="MM", help="go/no-go threshold on the FRE (default 1.0)")
    p.add_argument("--max-tre", type=float, default=0.5, metavar="MM", help="go/no-go threshold on the expected TRE at the target (default 0.5)")
    p.add_argument("--force", action="store_true", help="write the result even when it is a no-go")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the registration")


def read_pairs(path: Path, units: str) -> tuple[str, str, np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FileFormatError(f"file not found: {path}")
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        cols = r.fieldnames or []
        rows = list(r)
    frames = []
    for c in cols:
        m = re.fullmatch(r"x_([A-Za-z])", c.strip())
        if m:
            frames.append(m.group(1))
    if len(frames) != 2 or not all(f"{a}_{fr}" in cols for fr in frames for a in "xyz"):
        raise FileFormatError(f"{path.name}: expected columns x_A,y_A,z_A,x_B,y_B,z_B (e.g. x_W..z_W,x_I..z_I), got {cols}")
    s = MM if units == "mm" else 1.0
    try:
        P = [np.array([[float(row[f"{a}_{fr}"]) for a in "xyz"] for row in rows]) * s for fr in frames]
    except (TypeError, ValueError) as e:
        raise FileFormatError(f"{path.name}: non-numeric value ({e})") from e
    return frames[0], frames[1], P[0], P[1]


def run(args: argparse.Namespace) -> int:
    A, B, P_A, P_B = read_pairs(args.file, args.units)
    reg = paired_point(P_A, P_B)
    verdict = assess(reg, P_B, np.zeros(3), args.fle * MM, args.max_fre * MM, args.max_tre * MM)
    X_AB = reg.X_AB
    ang = np.degrees(np.arccos(np.clip((np.trace(X_AB[:3, :3]) - 1) / 2, -1, 1)))
    print(f"points          {reg.n} pairs, frames {A} <- {B}")
    print(f"X_{A}{B}           translation " + " ".join(f"{v * 1e3:.3f}" for v in X_AB[:3, 3]) + f" mm, rotation {ang:.3f} deg")
    print(f"FRE             {reg.fre * 1e3:.3f} mm RMS (largest residual {reg.residuals.max() * 1e3:.3f} mm)")
    print(f"expected TRE    {verdict.tre * 1e3:.3f} mm RMS at the {B} origin (FLE {args.fle:g} mm)")
    print(f"verdict         {'GO' if verdict.go else 'NO-GO'}: {verdict.reason}")
    if not verdict.go and not args.force:
        print("not written (a no-go); --force writes it anyway")
        return 3
    out = {f"X_{A}{B}": X_AB.tolist(), "frames": {"A": A, "B": B}, "units": "m", "fre": reg.fre, "tre_at_origin": verdict.tre,
           "fle": args.fle * MM, "go": verdict.go, "reason": verdict.reason, "n": reg.n, "residuals": reg.residuals.tolist()}
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0
