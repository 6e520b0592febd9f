"""``ronaf register --live patient|robot``: registrations from the cell's live streams."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from ronaf.compensation.cli.registration import report_and_write
from ronaf.models.errors import FileFormatError, RonafValueError
from ronaf.models.units import MM


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _json(path: Path | None, what: str, flag: str) -> dict:
    if path is None:
        raise RonafValueError(f"--live {what} needs {flag}")
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileFormatError(f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON ({e})") from None


def _tip(doc: dict, path) -> np.ndarray:
    try:
        tip = np.asarray(doc["tip_offset"], float)
    except KeyError:
        raise FileFormatError(f"{path}: no tip_offset (a pivot calibration from ronaf calibrate pivot)") from None
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise FileFormatError(f"{path}: tip_offset is not three finite numbers")
    return tip


def read_landmarks(path: Path) -> np.ndarray:
    """Planned landmarks (N, 3; m) from a CSV with columns x_I,y_I,z_I in mm (others ignored)."""
    if path is None or not Path(path).is_file():
        raise FileFormatError(f"landmarks file not found: {path} (--landmarks, columns x_I,y_I,z_I in mm)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        P = np.array([[float(r[c]) for c in ("x_I", "y_I", "z_I")] for r in rows]) * MM
    except (KeyError, TypeError, ValueError) as e:
        raise FileFormatError(f"{path}: expected columns x_I,y_I,z_I (mm) ({e})") from None
    if len(P) < 3:
        raise FileFormatError(f"{path}: {len(P)} landmarks; a registration needs at least 3 (better 4-6, spread)")
    return P


def _confirm(args) -> bool:
    if args.yes:
        return True
    try:
        return input("write it? [y/N] ").strip().lower() in ("y", "yes")
    except EOFError:
        return False


def run_live(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli.common import session, wire_profile
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.drivers.live import LiveFeed, landmarks_in_drb, robot_tracker_pairs
    from ronaf.models.robot import Robot

    cfg = read_config(args.config) if args.config else {}
    wire = wire_profile(args, cfg)
    if args.live == "patient":
        tip = _tip(_json(args.pointer, "patient", "--pointer"), args.pointer)
        P_I = read_landmarks(args.landmarks)
        X_WO = None
        if args.robot_tracker is not None:
            doc = _json(args.robot_tracker, "patient", "--robot-tracker")
            if "X_WO" not in doc:
                raise FileFormatError(f"{args.robot_tracker}: no X_WO (ronaf register with frames W and O)")
            X_WO = np.asarray(doc["X_WO"], float)
        s = session(args)
        feed = LiveFeed(s, wire, bodies=("pointer", "patient"))
        try:
            P_D, X_OD = landmarks_in_drb(feed, tip, P_I, _say, args.timeout)
        finally:
            feed.close()
            s.close()
        extra = {"X_OD": X_OD.tolist(), "landmarks_D": P_D.tolist()}
        if X_WO is not None:
            extra["X_WI"] = lambda X_DI: (X_WO @ X_OD @ X_DI).tolist()
        return report_and_write(args, "D", "I", P_D, P_I, extra, confirm=lambda: _confirm(args))
    tool = _json(args.tool, "robot", "--tool")
    X_MT = np.eye(4)
    X_MT[:3, 3] = _tip(tool, args.tool)
    if args.poses < 4:
        raise RonafValueError(f"--poses {args.poses}: a robot-tracker registration needs at least 4 poses")
    s = session(args)
    feed = LiveFeed(s, wire, bodies=("tool",), robot=True)
    try:
        P_W, P_O = robot_tracker_pairs(feed, Robot(), X_MT, args.poses, _say, args.timeout)
    finally:
        feed.close()
        s.close()
    # judged where it is used: the working volume the poses spanned, not the tracker's origin metres away
    return report_and_write(args, "W", "O", P_W, P_O, {"pairs_W": P_W.tolist(), "pairs_O": P_O.tolist()},
                            confirm=lambda: _confirm(args), target_B=P_O.mean(axis=0), target="the poses' centroid")
