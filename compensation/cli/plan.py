"""``ronaf plan``: implant shape -> path -> force-limited timing -> plan directory."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ronaf import __version__
from ronaf.compensation.calibration.files import COMPENSATIONS, compliance_model, read_placement, read_stiffness
from ronaf.compensation.precomp.precompensate import nominal_X_WI, precompensate
from ronaf.models.robot import Robot
from ronaf.planner.cavity import load_shape, soundbridge_dummy
from ronaf.planner.feeds import FeedParams
from ronaf.planner.plan import PathParams, params_dict, path_picture, plan_csv, plan_path, write_plan_dir
from ronaf.planner.path import KINDS
from ronaf.planner.timing import TimingParams
from ronaf.planner.trajectory import cartesian_figures, command_jerk_bound, time_path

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
    p.add_argument("--entry", choices=("plunge", "ramp"), default="plunge",
                   help="how the levels below the first are entered from the level above: plunge straight down "
                        "(default), or ramp down along the level's first ring (a helix about the centre; the ball's "
                        "tip, which barely cuts, meets the new layer moving sideways); see the README for what it "
                        "measured")
    p.add_argument("--ramp-slope", type=float, default=0.3, metavar="DZ_PER_LENGTH",
                   help="with --entry ramp: depth per length travelled (default 0.3, about 17 degrees); the ramp "
                        "keeps the plunge's force limit and its rate of descent")
    p.add_argument("--out", type=Path, default=Path("ronaf-plan"), metavar="DIR", help="plan directory to write (default ./ronaf-plan)")
    p.add_argument("--no-picture", action="store_true", help="skip path.png")
    p.add_argument("--force-limit", type=float, default=30.0, metavar="N", help="cutting force limit (default 30 N)")
    p.add_argument("--plunge-force-limit", type=float, default=15.0, metavar="N", help="force limit while sinking (default 15 N)")
    p.add_argument("--v-max", type=float, default=5.0, metavar="MM_S", help="largest cutting feed (default 5 mm/s)")
    p.add_argument("--material", choices=("bone", "oak"), default="bone", help="cutting-force preset (default bone)")
    p.add_argument("--turn-rate", type=float, default=4.0, metavar="RAD_S",
                   help="on curves, the feed direction (and the cutting force) turns at most this fast (default 4 rad/s; "
                        "the arm's force lags the feed by about 0.1 s)")
    p.add_argument("--force-smoothing-ms", type=float, default=20.0, metavar="MS",
                   help="smooth the predicted force along time (Gaussian sigma, default 20 ms; 0: off) so the "
                        "pre-compensated command does not jump where the force turns at a corner stop")
    p.add_argument("--dt", type=float, default=0.004, metavar="S", help="controller period (default 0.004 s)")
    p.add_argument("--compensation", choices=COMPENSATIONS, default="joint",
                   help="deflection model the commands are pre-compensated with (default joint: pose-dependent "
                        "joint stiffness; paper: the paper's diagonal; matrix: full 3x3 in the tool frame)")
    p.add_argument("--stiffness", type=Path, default=None, metavar="FILE.json",
                   help="identified stiffness from 'ronaf calibrate stiffness' (default: the RX90 defaults)")
    p.add_argument("--placement", type=Path, default=None, metavar="FILE",
                   help="X_WI, the implant frame in the robot base frame (JSON with X_WI, or 16 numbers in m); "
                        "default: the nominal milling pose")


def _shape_and_path_params(args: argparse.Namespace):
    if args.shape == "dummy":
        mesh, source = soundbridge_dummy(), "built-in Soundbridge-like dummy"
    else:
        mesh, source = load_shape(args.shape, args.units), str(args.shape)
    pp = PathParams(
        tool_radius=args.tool_radius * MM, clearance=args.clearance * MM,
        stepover=None if args.stepover is None else args.stepover * MM, scallop=args.scallop * MM,
        layer_depth=args.layer_depth * MM, entry=args.entry, ramp_slope=args.ramp_slope,
    )
    return mesh, source, pp


def path_points(args: argparse.Namespace) -> np.ndarray:
    """The burr centres (N, 3, m, frame I) of the path ``run`` would plan with these arguments: its
    geometry, without the timing, the pre-compensation or any file (the path does not depend on
    where the implant is)."""
    mesh, _, pp = _shape_and_path_params(args)
    path, _ = plan_path(mesh, pp)
    return path.points


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    mesh, source, pp = _shape_and_path_params(args)
    fp = FeedParams(force_limit=args.force_limit, plunge_force_limit=args.plunge_force_limit, v_max=args.v_max * MM,
                    material=args.material)
    tp = TimingParams(dt=args.dt, turn_rate=args.turn_rate, force_smoothing=args.force_smoothing_ms / 1e3)
    robot = Robot()
    model = compliance_model(args.compensation, robot, read_stiffness(args.stiffness) if args.stiffness else None)
    X_WI = read_placement(args.placement) if args.placement else nominal_X_WI(robot)
    path, rep = plan_path(mesh, pp)
    print(f"path      {rep.layers} layers, {rep.levels} levels, {len(path)} vertices, "
          f"{path.length() * 1e3:.0f} mm ({rep.compute_s:.2f} s)", file=sys.stderr)
    traj = time_path(path, pp.tool_radius, fp, tp)
    fmag = np.linalg.norm(traj.force, axis=1)
    print(f"timing    {len(traj.t)} setpoints at {tp.dt * 1e3:g} ms, milling time {traj.duration:.1f} s, "
          f"max predicted |F| {fmag.max():.1f} N ({traj.compute_s:.2f} s)", file=sys.stderr)
    comp = precompensate(robot, X_WI, traj.position, traj.force, model, dt=tp.dt, progress=_progress("pre-compensating"))
    p_cmd_I = (comp.p_cmd_W - X_WI[:3, 3]) @ X_WI[:3, :3]
    dmag = np.linalg.norm(comp.deflection_W, axis=1)
    print(f"compensate {args.compensation}: max expected deflection {dmag.max() * 1e3:.3f} mm, "
          f"joint speed peak {np.abs(np.diff(comp.q, axis=0)).max() / tp.dt:.3f} rad/s", file=sys.stderr)
    rows = {
        "t": traj.t, "x": traj.position[:, 0], "y": traj.position[:, 1], "z": traj.position[:, 2],
        "x_cmd": p_cmd_I[:, 0], "y_cmd": p_cmd_I[:, 1], "z_cmd": p_cmd_I[:, 2],
        "fx": traj.force[:, 0], "fy": traj.force[:, 1], "fz": traj.force[:, 2], "v": traj.v,
        "kind": np.array([KINDS[k] for k in traj.kind]), "layer": traj.layer,
    }
    fig_path = cartesian_figures(traj.t, traj.position)
    fig_cmd = cartesian_figures(traj.t, p_cmd_I)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_max = float(np.nan_to_num(dmag / fmag).max())  # m/N: the largest expected deflection per newton
    j_cmd_bound = command_jerk_bound(tp.j_max, c_max, fp.force_limit, tp.force_smoothing)
    print(f"cartesian burr centre max |v| {fig_path['v_max'] * 1e3:.2f} mm/s, |a| {fig_path['a_max']:.4f} m/s^2, "
          f"|j| {fig_path['j_max']:.3f} m/s^3 (limits {fp.v_max * 1e3:g} mm/s in the cut, {tp.a_max:g}, {tp.j_max:g}); "
          f"command |v| {fig_cmd['v_max'] * 1e3:.2f} mm/s, |a| {fig_cmd['a_max']:.3f} m/s^2, |j| {fig_cmd['j_max']:.2f} m/s^3 "
          f"(bound {j_cmd_bound:.0f})", file=sys.stderr)
    fmt = {k: ".9g" for k in ("x", "y", "z", "x_cmd", "y_cmd", "z_cmd", "v")} | {k: ".5g" for k in ("fx", "fy", "fz")} | {"t": ".3f"}
    joints = plan_csv({"t": traj.t} | {f"q{i + 1}": comp.q[:, i] for i in range(6)}, {"t": ".3f"} | {f"q{i + 1}": ".12g" for i in range(6)})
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
                   "v_plunge_max": fp.v_plunge_max, "v_air": fp.v_air, "corner_deg": tp.corner_deg,
                   "turn_rate": tp.turn_rate, "force_smoothing": tp.force_smoothing},
        "compensation": {"model": args.compensation, "stiffness_file": str(args.stiffness) if args.stiffness else None,
                         "parameters": _model_params(model), "max_expected_deflection_m": float(dmag.max())},
        "X_WI": X_WI,
        "robot": {"urdf": robot.urdf.name, "tool": asdict(robot.tool), "q_start": comp.q[0]},
        "milling_time_s": traj.duration,
        "cartesian": {"path": fig_path, "command": fig_cmd | {"j_bound": j_cmd_bound, "compliance_max_m_per_n": c_max},
                      "note": "finite differences at dt of the planned burr centre (x, y, z) and of the command (x_cmd, ...)"},
        "max_predicted_force_n": float(fmag.max()),
    }
    pic = None if args.no_picture else path_picture(path, f"{source}: {rep.layers} layers")
    out = write_plan_dir(args.out, rows, meta, pic, fmt, extra={"joints.csv": joints})
    print(f"wrote     {out}/plan.csv, joints.csv, plan.json{'' if pic is None else ', path.png'} "
          f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def _model_params(model) -> dict | None:
    if model is None:
        return None
    d = {"name": model.name}
    for k in ("k", "C_T", "kq", "tool_k"):
        v = getattr(model, k, None)
        if v is not None:
            d[k] = [None if not np.isfinite(x) else float(x) for x in np.ravel(v)] if k != "C_T" else np.asarray(v).tolist()
    return d


def _progress(label: str):
    """A progress callback for long loops: a line on stderr every 10 % (a live counter on a tty)."""
    tty = sys.stderr.isatty()
    state = {"last": -1}

    def report(k: int, n: int) -> None:
        pct = int(100 * (k + 1) / max(n, 1))
        if tty and pct != state["last"]:
            print(f"\r{label} {pct:3d} %", end="" if pct < 100 else "\n", file=sys.stderr, flush=True)
        elif not tty and pct // 10 != state["last"] // 10:
            print(f"{label} {pct:3d} %", file=sys.stderr, flush=True)
        state["last"] = pct

    return report
