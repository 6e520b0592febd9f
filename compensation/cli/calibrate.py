"""``ronaf calibrate ...``: stiffness identification, pivot calibration, one calibration file, the implant's
placement composed from the registrations."""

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
    s.add_argument("--tool-bench", type=Path, metavar="CSV",
                   help="with the tool marker on the spindle body (it does not see the shank bend): the tool on a bench, "
                        "spindle clamped, loads hung on the ball across the shank, columns load_n,displacement_mm (a dial "
                        "indicator on the ball); the fitted compliance is recorded and printed, the value [corrector] "
                        "unseen_tool_um_per_n takes to make the tracker loop see the ball (docs/CELL.md)")
    s.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the identified model")
    s.set_defaults(_calibrate=_stiffness)
    pv = sub.add_parser("pivot", help="tip offset of a pointer or tool marker by pivoting",
                        description="Pivot calibration: the tip offset in the marker frame and the pivot point in the "
                                    "tracker frame. FILE holds tracker poses of the marker: one per line as 16 numbers "
                                    "(row-major 4x4), or stacked 4x4 blocks, or CSV of either; or --live takes them from "
                                    "the tracker's stream (the pointer pivoted in a divot; for the tool, the burr held in "
                                    "a divot or the robot pivoting about the burr centre).")
    pv.add_argument("file", type=Path, nargs="?", metavar="FILE", help="marker poses (or --live)")
    pv.add_argument("--body", choices=("pointer", "tool"), default=None,
                    help="what is calibrated: written into the output, so ronaf calibrate assemble knows it (tool: X_MT)")
    pv.add_argument("--live", action="store_true", help="collect the poses of --body from the tracker stream")
    pv.add_argument("--seconds", type=float, default=30.0, metavar="S", help="with --live: how long to collect (default 30)")
    pv.add_argument("--units", choices=("mm", "m"), default="mm", help="translation units in FILE (default mm)")
    pv.add_argument("--method", choices=("mls", "mls-refined", "algebraic"), default="algebraic",
                    help="algebraic ([R | -I] least squares, default: the most accurate in benchmarks/README.md), "
                         "mls (the paper's Modified Least Squares sphere fit) or mls-refined (MLS + geometric refinement)")
    pv.add_argument("--no-robust", action="store_true", help="keep every pose (default: reject outliers and count them)")
    pv.add_argument("--min-spread", type=float, default=15.0, metavar="DEG", help="least rotation about two axes (default 15)")
    pv.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the result")
    from ronaf.compensation.cli.common import add_connection

    add_connection(pv)
    pv.set_defaults(_calibrate=_pivot)
    a = sub.add_parser("assemble", help="one calibration file for ronaf serve --calibration from the outputs of each step",
                       description="Assemble the calibration ronaf serve --calibration reads: X_MT from the tool's pivot "
                                   "(ronaf calibrate pivot --body tool), X_DI from the patient registration (ronaf register "
                                   "with frames D and I, or --live patient), and where given X_WO (ronaf register, frames W "
                                   "and O) and the pointer's pivot. Each file's kind is read from its content.")
    a.add_argument("files", type=Path, nargs="+", metavar="FILE.json", help="calibration outputs, in any order")
    a.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write the calibration")
    a.set_defaults(_calibrate=_assemble)
    pl = sub.add_parser("place", help="X_WI for ronaf plan --placement from X_WO, the reference's pose and X_DI",
                        description="Compose the implant's placement in the robot frame, X_WI = X_WO X_OD X_DI, from the "
                                    "robot-tracker registration (ronaf register, frames W and O), the patient "
                                    "reference's pose in the tracker frame while the patient lies as planned (X_OD: "
                                    "tracker poses of the reference held still, as for pivot: 16 numbers a line or 4x4 "
                                    "blocks; their mean is taken) and the patient registration (frames D and I). "
                                    "ronaf register --live patient --robot-tracker writes X_WI itself.")
    pl.add_argument("X_WO", type=Path, metavar="X_WO.json", help="the robot-tracker registration")
    pl.add_argument("X_DI", type=Path, metavar="X_DI.json", help="the patient registration")
    pl.add_argument("--reference", type=Path, required=True, metavar="POSES",
                    help="tracker poses of the patient reference (X_OD), held still")
    pl.add_argument("--units", choices=("mm", "m"), default="mm", help="the poses' translations (default mm)")
    pl.add_argument("--max-spread", type=float, default=0.5, metavar="MM",
                    help="refuse poses of the reference farther than this from their mean (default 0.5: it moved)")
    pl.add_argument("--out", type=Path, required=True, metavar="FILE.json", help="where to write X_WI")
    pl.set_defaults(_calibrate=_place)


def _assemble(args: argparse.Namespace) -> int:
    from ronaf.compensation.calibration.collect import assemble

    docs = {f: _read_json(Path(f)) for f in args.files}
    out = assemble(docs)
    for name, src in out["sources"].items():
        print(f"{name:15s} from {src}")
    c = out["checks"]
    print(f"checks          tool RMS {c['tool_rms_error_m'] * 1e3:.3f} mm ({c['tool_quality']}), registration FRE "
          f"{c['registration_fre_m'] * 1e3:.3f} mm, expected TRE {c['registration_tre_m'] * 1e3:.3f} mm, "
          f"{'GO' if c['registration_go'] else 'NO-GO'}")
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote           {args.out} (ronaf serve --calibration {args.out})")
    return 0


def _read_json(path: Path):
    """A calibration step's JSON output; FileFormatError naming the file where it is missing or not JSON."""
    from ronaf.models.errors import FileFormatError

    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileFormatError(f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON ({e})") from None


def _pose_entry(path: Path, name: str) -> np.ndarray:
    """The pose ``name`` (e.g. "X_WO") of a registration's JSON, checked; a clear error otherwise."""
    from ronaf.models.errors import FileFormatError
    from ronaf.models.poses import check_pose

    doc = _read_json(path)
    if not isinstance(doc, dict) or name not in doc:
        held = ", ".join(k for k in doc if k.startswith("X_")) if isinstance(doc, dict) else "no pose"
        raise FileFormatError(f"{path}: expected {name} (as ronaf register writes it), it holds {held or 'no pose'}")
    return check_pose(np.asarray(doc[name], float), f"{path.name} {name}")


def _place(args: argparse.Namespace) -> int:
    from ronaf.compensation.calibration.files import compose_placement, mean_pose, read_poses
    from ronaf.compensation.cli.registration import pose_line
    from ronaf.models.errors import RonafValueError

    X_WO, X_DI = _pose_entry(args.X_WO, "X_WO"), _pose_entry(args.X_DI, "X_DI")
    poses = read_poses(args.reference, args.units)
    X_OD = mean_pose(poses)
    spread = np.linalg.norm(poses[:, :3, 3] - X_OD[:3, 3], axis=1).max()
    if spread > args.max_spread * 1e-3:
        raise RonafValueError(f"{args.reference}: the reference's poses lie up to {spread * 1e3:.2f} mm from their mean "
                              f"(more than --max-spread {args.max_spread:g} mm): it moved while they were recorded")
    X_WI = compose_placement(X_WO, X_OD, X_DI)
    print(f"reference       {len(poses)} poses, within {spread * 1e3:.3f} mm of their mean")
    print(pose_line("X_WI", X_WI))
    out = {"X_WI": X_WI.tolist(), "X_OD": X_OD.tolist(), "units": "m",
           "sources": {"X_WO": str(args.X_WO), "X_DI": str(args.X_DI), "X_OD": str(args.reference)}}
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote           {args.out} (ronaf plan --placement {args.out})")
    return 0


def run(args: argparse.Namespace) -> int:
    return args._calibrate(args)


def _pivot(args: argparse.Namespace) -> int:
    from ronaf.compensation.calibration.files import read_poses
    from ronaf.compensation.calibration.pivot import pivot_calibration

    if args.live:
        X = _live_pivot(args)
    elif args.file is None:
        from ronaf.models.errors import RonafValueError

        raise RonafValueError("give FILE (marker poses) or --live --body BODY")
    else:
        X = read_poses(args.file, args.units)
    res = pivot_calibration(X, args.method, robust=not args.no_robust, min_spread_deg=args.min_spread)
    mm = 1e3
    print(f"poses           {res.n_poses} used, {res.n_outliers} rejected as outliers, spread {res.angular_spread_deg:.1f} deg")
    print("tip offset      " + " ".join(f"{v * mm:9.3f}" for v in res.tip_offset) + f" mm (marker frame), |t| "
                                                                                    f"{res.radius * mm:.3f} mm")
    print("pivot point     " + " ".join(f"{v * mm:9.3f}" for v in res.pivot_point) + " mm (tracker frame)")
    print(f"RMS error       {res.rms_error * mm:.3f} mm (RMS of the tip spread)   centre std error "
          + " ".join(f"{v * mm:.3f}" for v in res.centre_std_error) + " mm")
    print(f"quality         {res.quality} ({res.method})")
    doc = res.to_json() | ({"body": args.body} if args.body else {})
    atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0


def _live_pivot(args: argparse.Namespace) -> np.ndarray:
    from ronaf.compensation.cli.common import session, wire_profile
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.drivers.live import LiveFeed, pivot_poses
    from ronaf.models.errors import RonafValueError

    if args.body is None:
        raise RonafValueError("--live needs --body pointer or --body tool (whose marker the tracker reports)")
    cfg = read_config(args.config) if args.config else {}
    s = session(args)
    feed = LiveFeed(s, wire_profile(args, cfg), bodies=(args.body,))
    try:
        print(f"pivot the {args.body} about its tip for {args.seconds:g} s ...", file=sys.stderr, flush=True)
        return pivot_poses(feed, args.body, args.seconds, lambda text: print(text, file=sys.stderr, flush=True))
    finally:
        feed.close()
        s.close()


def _stiffness(args: argparse.Namespace) -> int:
    data = read_push_csv(args.file)
    ident = identify(data)
    k = ident.k / 1e3
    poses = f" from {len(np.unique(np.round(data.q, 6), axis=0))} poses" if data.q is not None else ""
    print(f"samples         {ident.n}{poses}")
    print(f"diagonal k      kx {k[0]:.2f}  ky {k[1]:.2f}  kz {k[2]:.2f} N/mm (tool frame)   RMS residual "
          f"{ident.rms_residual_diag * 1e3:.4f} mm")
    print("matrix C        " + "  ".join("[" + " ".join(f"{v * 1e3:8.5f}" for v in row) + "]" for row in ident.C) + " mm/N")
    print(f"                R^2 {' '.join(f'{v:.4f}' for v in ident.r2)}   RMS residual {ident.rms_residual * 1e3:.4f} mm")
    if ident.kq is not None:
        kq = " ".join("rigid" if not np.isfinite(v) else f"{v / 1e3:.1f}" for v in ident.kq)
        print(f"joint kq        {kq} kN m/rad; tool {' '.join(f'{v / 1e3:.2f}' for v in ident.tool_k)} N/mm")
        print(f"                R^2 {' '.join(f'{v:.4f}' for v in ident.r2_joint)}   RMS residual "
              f"{ident.rms_residual_joint * 1e3:.4f} mm")
    print(f"linearity       {ident.linearity * 100:.2f} % of the displacement only a quadratic term explains")
    model, why = ident.choice
    print(f"use             --compensation {model}: {why}")
    for n in ident.notes:
        print(f"note            {n}", file=sys.stderr)
    out = ident.to_json()
    if args.tool_bench is not None:
        from ronaf.compensation.calibration.identify import lateral_compliance_fit, read_tool_bench_csv

        loads, d = read_tool_bench_csv(args.tool_bench)
        c, res = lateral_compliance_fit(loads, d)
        out["tool_bench_m_per_n"] = c
        print(f"tool bench      {c * 1e6:.2f} um/N across the shank (RMS residual {res * 1e6:.2f} um over {len(loads)} loads); "
              f"[corrector] unseen_tool_um_per_n = {c * 1e6:.2f} makes the tracker loop see the ball (docs/CELL.md)")
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0
