"""``ronaf register``: paired-point registration from a CSV of corresponding points."""

from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path

import numpy as np

from ronaf.compensation.cli.registration import report_and_write
from ronaf.models.errors import FileFormatError, RonafValueError
from ronaf.models.units import MM


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Rigid registration from corresponding points. FILE is CSV with columns x_A,y_A,z_A,x_B,y_B,z_B where A and B "
        "are frame letters (W robot base, O tracker, I implant, ...): e.g. x_W,y_W,z_W,x_I,y_I,z_I for landmarks "
        "pointed in the robot frame and their planned positions in the implant frame. Writes X_AB (e.g. X_WI, the "
        "placement 'ronaf plan --placement' reads) with the FRE and the expected TRE (at the B origin, or for frames W "
        "and O at the points' centroid: --target), and refuses a no-go result unless --force.")
    p.description += (
        " With --live the points come from the cell's streams: 'patient' asks for each planned landmark in turn, takes "
        "it when the pointer tip holds still in the patient reference's frame (within 0.25 mm for 0.5 s) and writes "
        "X_DI (with X_WI when --robot-tracker is given); 'robot' takes the burr centre in both frames at each still "
        "robot pose and writes X_WO.")
    p.add_argument("file", type=Path, nargs="?", metavar="FILE", help="point pairs (CSV), or --live")
    p.add_argument("--live", choices=("patient", "robot"), default=None,
                   help="register from the live streams: the patient (pointer on landmarks) or the robot (tool marker)")
    p.add_argument("--pointer", type=Path, default=None, metavar="FILE.json", help="--live patient: the pointer's pivot")
    p.add_argument("--landmarks", type=Path, default=None, metavar="FILE.csv",
                   help="--live patient: the planned landmarks, columns x_I,y_I,z_I (mm)")
    p.add_argument("--robot-tracker", type=Path, default=None, metavar="X_WO.json",
                   help="--live patient: the robot-tracker registration, to write X_WI (ronaf plan --placement) too")
    p.add_argument("--tool", type=Path, default=None, metavar="FILE.json", help="--live robot: the tool's pivot (X_MT)")
    p.add_argument("--poses", type=int, default=8, metavar="N", help="--live robot: robot poses to take (default 8)")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="--live: give up after this long per step")
    p.add_argument("--yes", action="store_true", help="--live: write a GO result without asking")
    p.add_argument("--units", choices=("mm", "m"), default="mm", help="coordinates in FILE (default mm)")
    p.add_argument("--fle", type=float, default=0.35, metavar="MM",
                   help="fiducial localisation error, RMS (default 0.35, NDI Polaris)")
    p.add_argument("--max-fre", type=float, default=1.0, metavar="MM", help="go/no-go threshold on the FRE (default 1.0)")
    p.add_argument("--max-tre", type=float, default=0.5, metavar="MM",
                   help="go/no-go threshold on the expected TRE at the target (default 0.5)")
    p.add_argument("--force", action="store_true", help="write the result even when it is a no-go")
    p.add_argument("--target", choices=("auto", "origin", "centroid"), default="auto",
                   help="where the expected TRE is judged: the B frame's origin (the implant's, for a patient "
                        "registration) or the points' centroid (the working volume, for a robot-tracker registration); "
                        "auto: the centroid for frames W and O, the origin otherwise")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the registration")
    from ronaf.compensation.cli.common import add_connection

    add_connection(p)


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
    if args.live is not None:
        from ronaf.compensation.cli.register_live import run_live

        return run_live(args)
    if args.file is None:
        raise RonafValueError("give FILE (point pairs) or --live patient|robot")
    A, B, P_A, P_B = read_pairs(args.file, args.units)
    if args.target == "centroid" or (args.target == "auto" and (A, B) == ("W", "O")):
        return report_and_write(args, A, B, P_A, P_B, target_B=P_B.mean(axis=0), target="the points' centroid")
    return report_and_write(args, A, B, P_A, P_B)
