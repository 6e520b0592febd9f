"""One seed of a dry run in three stages, each a task a worker process (or this one) can run:
``prepare`` (calibrate on the simulated cell, plan with what was identified), ``stream`` (one variant
in lockstep) and ``finish`` (score the variants, write metrics.json, the traces, the maps and
report.html). ``dryrun.runner`` spreads the stages of all seeds over the workers."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ronaf.compensation.precomp.job import PlanJob, make_plan_dirs, path_points
from ronaf.models.errors import RonafValueError
from ronaf.models.units import MM

VARIANTS = ("none", "paper", "paper-tip", "precomp", "full")  # a dry run's default
OPTIONAL = ("paper-tip-raw",)  # asked for by name (--variants)
UNCOMPENSATED = ("none", "paper", "paper-tip", "paper-tip-raw")  # the variants that stream the plan without pre-compensation
STABLE_LOOP = 0.5  # paper-tip's gain: at most this over the largest loop eigenvalue (docs/SIMULATOR.md)


@dataclass(frozen=True)
class DryRunOptions:
    """What a dry run is asked for: the implant shape (a mesh path or 'dummy') and its units, the
    variants, the worker processes (``jobs``; None: one per core, 1: everything in this process),
    and for a wall-clock run the endpoint and cell name the streamer uses and the wire profile it and
    the cell speak (None: ronaf's own)."""

    shape: str = "dummy"
    units: str | None = None
    variants: tuple[str, ...] = VARIANTS
    realtime: bool = False
    listen: str = "tcp/127.0.0.1:7447"
    cell: str = "ronaf"
    jobs: int | None = None
    wire: object = None  # a WireProfile, with --realtime
    zenoh_config: str | None = None  # with --realtime: the file whose [zenoh] table both sessions take (TLS, access control)
    robot: str | None = None  # with --realtime: the cell behind a controller's interface and ronaf's bridge (rsi, staubli)


def check_variants(text: str) -> tuple[str, ...]:
    """The --variants list, checked."""
    variants = tuple(v.strip() for v in text.split(",") if v.strip())
    known = VARIANTS + OPTIONAL
    bad = [v for v in variants if v not in known]
    if bad or not variants:
        raise RonafValueError(f"--variants: unknown {bad or 'empty list'} (known: {', '.join(known)})")
    return tuple(v for v in ("none", "paper", "paper-tip", "paper-tip-raw", "precomp", "full") if v in variants)  # table order


def streamed(variants) -> list[str]:
    """The variants that are streamed: each one has a stream of its own."""
    return list(variants)


def variant_configs(base, k_paper: tuple, X_MT, X_DI, tip_gain: float = 1.0) -> dict:
    """The variants' corrector settings from ``base`` (the config's [safety] and [corrector]):

    - none: the uncompensated plan, no online correction (the plan's force-limited feeds and the
      stream's feed override only);
    - paper: the paper's system, which corrects the position *estimate*, not the tip: none's motion,
      with the burr's estimated position (the local map, the breakthrough detector, the envelope's
      expectation) through the paper's diagonal stiffness k_paper (N/m); its row adds the paper's
      estimator (``dryrun.estimators``);
    - paper-tip: the paper's next step, the tip corrected online from the measured force through the
      paper's diagonal stiffness at the gain ``tip_gain`` (``stable_tip_gain``), with full's filters,
      release and safety settings; paper-tip-raw: the same at the paper's gain 1;
    - precomp: ronaf's pre-compensated plan alone;
    - full: the pre-compensated plan with the online corrections ([corrector]'s force correction,
      "scale" by default, and the tracker loop with the calibration X_MT, X_DI and [corrector]'s
      unseen_tool_um_per_n)."""
    from ronaf.models.stiffness import ToolDiagonal

    paper = ToolDiagonal(tuple(k_paper))
    off = replace(base, use_force=False, X_MT=None, X_DI=None)
    tip = replace(base, use_force=True, X_MT=None, X_DI=None, model=paper, force_correction="measured")
    return {"none": off, "paper": replace(off, model=paper), "paper-tip": replace(tip, measured_gain=tip_gain),
            "paper-tip-raw": replace(tip, measured_gain=1.0), "precomp": off,
            "full": replace(base, use_force=True, X_MT=X_MT, X_DI=X_DI)}


def stable_tip_gain(k_paper: tuple, identified, plan, robot) -> tuple[float, float]:
    """(gain, lambda_max): the gain of the measured-force loop through the paper's diagonal model
    that keeps gain x lambda_max at STABLE_LOOP, at most 1. lambda_max is the largest generalized
    eigenvalue of the paper's compliance over the identified one at the plan's first cutting pose:
    against a stiff contact the loop corrects kappa C_paper F while the arm gives C_true F, so its
    gain along a direction is kappa times that eigenvalue (the identified model standing in for
    the truth, which a cell does not know)."""
    from scipy.linalg import eigh

    from ronaf.models.stiffness import ToolDiagonal

    cut = np.flatnonzero(plan.p_I[:, 2] < plan.tool_radius)
    k = int(cut[0]) if len(cut) else 0
    _, X_WT, J = robot.fk_sensor_jacobian(plan.q[k])
    C_paper = ToolDiagonal(tuple(k_paper)).compliance_from_fk(X_WT, J)
    C_ident = identified.compliance_from_fk(X_WT, J)
    lam = float(eigh(0.5 * (C_paper + C_paper.T), 0.5 * (C_ident + C_ident.T), eigvals_only=True)[-1])
    return min(1.0, STABLE_LOOP / lam), lam


def log_to(label: str):
    """A logger that prints whole lines on stderr, each starting with ``label`` (seeds and plans
    report at the same time from several processes)."""
    def log(line: str) -> None:
        print(f"{label}{line}", file=sys.stderr, flush=True)
    return log


@dataclass
class Prepared:
    """A seed made ready to stream: the calibration, the two plans (none, full: the uncompensated
    and the pre-compensated one, as the streamer reads them), each variant's plan name and corrector
    settings, where the implant truly is (X_WI_true), the tool's radius and the material, where the
    registered implant lies in the true one (X_IP) and the planned bed placed both ways (beds:
    registered, true; ``dryrun.scoring.Bed``)."""

    calibration: object
    plans: dict
    configs: dict
    X_WI_true: np.ndarray
    tool_radius: float
    material: str
    X_IP: np.ndarray | None  # None until ``place_beds``
    beds: tuple | None
    wall_s: float
    tuning: dict  # the settings the dry run chose (paper-tip's gain and why) and the [safety] in force


def plan_job(opts: DryRunOptions, cfg: dict) -> PlanJob:
    """The dry run's plan job: the config's [plan] table for the shape, not yet placed or compensated."""
    plan_cfg = dict(cfg.get("plan", {}))
    return PlanJob.from_options(plan_cfg, "[plan]").with_(shape=opts.shape, units=opts.units, compensation="none")


def time_plan(job: PlanJob) -> tuple:
    """The job's path planned and timed (``precomp.job.timed_plan``): it depends on neither the
    calibration nor the placement, so it can be made while the cell is calibrated."""
    from ronaf.compensation.precomp.job import timed_plan

    return timed_plan(job)


def prepare(opts: DryRunOptions, cfg: dict, world, out: Path, log=None, timed=None) -> Prepared:
    """``prepare_none`` then ``plan_full``: a seed made ready to stream every variant."""
    prep = prepare_none(opts, cfg, world, out, log, timed)
    prep.plans["full"] = plan_full(opts, cfg, prep, out, log, timed)
    return prep


def prepare_none(opts: DryRunOptions, cfg: dict, world, out: Path, log=None, timed=None, beds: bool = True) -> Prepared:
    """1. calibrate on the simulated cell (the path's geometry in I, which does not depend on the
    calibration, gives the landmarks); 2. plan with what was identified: the uncompensated plan
    (plan-none in ``out``: plan.npz and plan.json, what the streamer loads; ``ronaf plan`` writes the
    CSV files), where the registered implant lies in the true one and the planned bed both ways. The variants that
    stream plan-none can start; ``plan_full`` makes the pre-compensated plan. ``timed``: a callable
    giving the path planned and timed (``time_plan``), made elsewhere meanwhile. ``beds`` False: the
    placement and the beds are left to ``place_beds`` (for scoring; the streams do not need them)."""
    from ronaf.compensation.dryrun.calibrate import TouchOptions, calibrate
    from ronaf.compensation.online.tables import corrector_config
    from ronaf.compensation.precomp.job import remember_timed
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.sim.world import true_X_WI
    from ronaf.models.io import atomic_write_text
    from ronaf.models.robot import Robot

    t0 = time.perf_counter()
    log = log or log_to("")
    out.mkdir(parents=True, exist_ok=True)
    X_WI_true = true_X_WI(Robot())
    job = plan_job(opts, cfg)
    log(f"calibrating on the simulated cell ({world.world} world, seed {world.seed}) ...")
    cal = calibrate(world, X_WI_true, path_points(job), log, TouchOptions.from_table(cfg.get("registration")),
                    job.tool_radius_mm * MM)
    atomic_write_text(out / "stiffness.json", json.dumps(cal.stiffness, indent=2) + "\n")
    atomic_write_text(out / "placement.json", json.dumps({"X_WI": cal.X_WI.tolist()}, indent=2) + "\n")
    atomic_write_text(out / "calibration.json", json.dumps({"X_MT": cal.X_MT.tolist(), "X_DI": cal.X_DI.tolist(),
                                                            "X_WO": cal.X_WO.tolist()}, indent=2) + "\n")
    if timed is not None:
        remember_timed(job, *timed())
    log(f"planning with the identified stiffness ({cal.model} model) and the registered placement ...")
    make_plan_dirs([(job.with_(placement=out / "placement.json"), out / "plan-none", False)], log=log, csv_files=False)
    plans = {"none": StreamPlan.from_dir(out / "plan-none")}
    # the stream's own defaults: the envelope that protects the dura as ronaf serve keeps it, unless
    # the config's [safety] table says otherwise (said, and in metrics.json)
    base = corrector_config(cfg, None)
    if cfg.get("safety"):
        log(f"[safety] of the config in force: {json.dumps(cfg['safety'])}")
    from ronaf.compensation.calibration.files import compliance_model

    gain, lam = stable_tip_gain(tuple(cal.k_paper), compliance_model(cal.model, Robot(), cal.stiffness), plans["none"], Robot())
    cc = variant_configs(base, tuple(cal.k_paper), cal.X_MT, cal.X_DI, gain)
    configs = {name: ("none" if name in UNCOMPENSATED else "full", cc[name]) for name in cc}
    meta = json.loads((out / "plan-none" / "plan.json").read_text())
    from ronaf.compensation.online.tables import safety_table

    tuning = {"paper_tip_gain": gain, "paper_tip_lambda_max": lam, "safety": safety_table(base.limits)}
    prep = Prepared(cal, plans, configs, X_WI_true, float(meta["tool"]["radius"]), str(meta["material"]), None, None,
                    time.perf_counter() - t0, tuning)
    if beds:
        place_beds(prep, world)
    return prep


def place_beds(prep: Prepared, world) -> tuple:
    """(the planned bed as registered, where it truly is, X_IP: where the registered implant lies in
    the true one), set on ``prep`` once: what the variants are scored against."""
    from ronaf.compensation.dryrun.scoring import Bed

    if prep.beds is None:
        plan, r = prep.plans["none"], prep.tool_radius
        prep.X_IP = registered_placement(world, prep.calibration, prep.X_WI_true, plan, r)
        prep.beds = (Bed.of(plan, r, prep.X_IP), Bed.of(plan, r, None))  # on the burr centres the plans share
        prep.tuning["registration_budget"] = registration_budget(world, prep, plan, r)
    return prep.beds + (prep.X_IP,)


def registration_budget(world, prep: Prepared, plan, r: float) -> dict:
    """The registration's error (mm) in the frame the tracker loop steers to (``registered_placement``):
    at the bed (the target of the calibration's TRE), its rms over the planned centres in the bone (as
    far from the true path as the registration alone puts them), and what each estimate adds at the
    bed: the same with the tool calibration, the patient registration, or the tracker (its noise and
    volumetric error) swapped for the simulated truth,
    one at a time (the error with it, less the error without; negative where that estimate's error
    happens to cancel another's)."""
    from ronaf.compensation.dryrun.scoring import nearest_within
    from ronaf.compensation.sim.world import make_cell
    from ronaf.models.poses import invert_pose

    cal = prep.calibration
    target = np.asarray(cal.figures["tre_target_I_mm"]) * MM

    def at_bed(X_IP: np.ndarray) -> float:
        return float(np.linalg.norm(X_IP[:3, :3] @ target + X_IP[:3, 3] - target) / MM)

    cell = make_cell(world, prep.X_WI_true)
    X_MT_true, X_DI_true = invert_pose(cell.X_TM), invert_pose(cell.X_WD0) @ prep.X_WI_true
    total = at_bed(prep.X_IP)
    swapped = {"tool_calibration_mm": (world, replace(cal, X_MT=X_MT_true)),
               "patient_registration_mm": (world, replace(cal, X_DI=X_DI_true)),
               "tracker_mm": (replace(world, tracker_noise_mm=0.0, tracker_abs_mm=0.0), cal)}
    c = plan.p_I[plan.p_I[:, 2] < r]
    c = c if len(c) else plan.p_I
    # over the bed as the anatomical error measures it: the distance of each planned centre, placed
    # where the registration puts it, from the planned path where it truly belongs
    # each placed centre's own true position (a point of the true bed's grid) bounds the search
    d = nearest_within(prep.beds[1].grid, c @ prep.X_IP[:3, :3].T + prep.X_IP[:3, 3], c)
    out = {"at_bed_mm": total, "rms_over_bed_mm": float(np.sqrt(np.mean(d**2)) / MM)}
    for name, (w, c) in swapped.items():
        out[name] = total - at_bed(registered_placement(w, c, prep.X_WI_true, plan, r))
    return out


def plan_full(opts: DryRunOptions, cfg: dict, prep: Prepared, out: Path, log=None, timed=None):
    """The plan pre-compensated with the model the calibration of ``prep`` chose (plan-full in
    ``out``, with its picture), as the streamer reads it."""
    from ronaf.compensation.precomp.job import remember_timed
    from ronaf.compensation.precomp.plandir import StreamPlan

    job = plan_job(opts, cfg)
    if timed is not None:
        remember_timed(job, *timed())
    placed = job.with_(placement=out / "placement.json", compensation=prep.calibration.model,
                       stiffness=out / "stiffness.json")
    make_plan_dirs([(placed, out / "plan-full", True)], log=log or log_to(""), csv_files=False, log_path=False)
    return StreamPlan.from_dir(out / "plan-full")


def stream_only(name: str, prep: Prepared, world, opts: DryRunOptions | None = None, progress=None):
    """One variant of a prepared seed in lockstep (``dryrun.lockstep``), or at wall-clock pace over
    zenoh with ``opts.realtime``: its run."""
    from ronaf.compensation.dryrun.lockstep import run_variant, run_variant_realtime

    plan_name, config = prep.configs[name]
    plan = prep.plans[plan_name]
    if opts is not None and opts.realtime:
        return run_variant_realtime(name, plan, world, prep.X_WI_true, config, opts.listen, opts.cell, progress, prep.material,
                                    prep.tool_radius, wire=opts.wire, zenoh_config=opts.zenoh_config, robot=opts.robot)
    return run_variant(name, plan, world, prep.X_WI_true, config, progress, prep.material, prep.tool_radius)


def stream(name: str, prep: Prepared, world, opts: DryRunOptions, out: Path, progress=None):
    """``stream_only``, its trace and local map written into ``out`` (traces/, maps/). Returns the
    run (``score_variant`` scores it)."""
    from ronaf.compensation.dryrun.lockstep import save_trace
    from ronaf.compensation.online.localmap import save_arrays, save_picture

    run = stream_only(name, prep, world, opts, progress)
    save_trace(run, out / "traces" / f"{name}.npz")
    save_arrays(run.map, out / "maps" / f"{name}.npz")
    save_picture(run.map, out / "maps" / f"{name}.png", f"local map ({name})")
    return run


# every metric of a variant, under its metrics.json name (score_variant's keys; a study's columns)
VARIANT_METRICS = (
    "anatomical_max_error_mm", "anatomical_rms_error_mm", "anatomical_max_overcut_mm", "anatomical_floor_overcut_mm",
    "anatomical_wall_overcut_mm", "max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm",
    "rms_tracking_error_mm", "max_overcut_mm", "floor_overcut_mm", "wall_overcut_mm", "worst_error_at_mm",
    "worst_overcut_at_mm", "max_force_n", "milling_time_s", "deadline_misses", "finished", "final_state", "stop_reason",
    "stop_said",
    "sim_unsettled_pct", "breakthrough_mm", "breached_area_mm2", "breakthrough_detected", "detections", "false_alarms",
    "detection_latency_ms", "penetration_at_detection_mm", "map_rms_error_mm", "map_max_error_mm", "resumes")


def score_variant(run, prep: Prepared, world) -> dict:
    """One variant's metrics (``dryrun.scoring.score``, the local map's and the breakthrough figures:
    the keys of VARIANT_METRICS)."""
    from ronaf.compensation.dryrun.scoring import score

    registered, true, _ = place_beds(prep, world)
    m = score(run, registered, true, prep.tool_radius)
    m["stop_reason"] = run.reason
    m["stop_said"] = stop_said(run)
    return m | navigation_metrics(run, world, prep.X_IP, prep.tool_radius)


def early_figures(prep: Prepared, results: dict, variants) -> list | None:
    """The report's figures of the variant it shows and the one it compares (``report.path_figures``),
    once both are in ``results`` ((run, metrics) by name) and others are still to come; else None."""
    from ronaf.compensation.dryrun.report import compared, path_figures

    shown = [n for n in compared(variants) if n is not None]
    if not all(n in results for n in shown) or all(n in results for n in streamed(variants)):
        return None
    return path_figures({n: results[n][0] for n in shown}, {n: results[n][1] for n in shown}, prep.plans["full"],
                        prep.beds[0], prep.tool_radius)


def stop_said(run) -> str:
    """What the stream said as it left running for the last time: the check that ended the run, its
    value and its limit ("force 36.97 N over the limit 35 N: ..."); empty for a run that finished."""
    if run.finished or not run.events:
        return ""
    last_running = max((i for i, e in enumerate(run.events) if e[1].name == "RUNNING"), default=-1)
    return run.events[min(last_running + 1, len(run.events) - 1)][3]


def finish(opts: DryRunOptions, cfg: dict, world, out: Path, prep: Prepared, results: dict, wall_s: float,
           drawn: list | None = None) -> dict:
    """One seed's metrics from its variants' (``stream``'s run and ``score_variant``'s metrics, by
    name): the paper's estimator against ronaf's, the calibration's figures, the goals; metrics.json,
    the plans' CSV files and report.html (``drawn``: its ``early_figures``) written into ``out``."""
    from ronaf.compensation.calibration.files import compliance_model
    from ronaf.compensation.dryrun import estimators
    from ronaf.compensation.dryrun.goals import judge
    from ronaf.compensation.sim.simworld import as_table
    from ronaf.models.robot import Robot
    from ronaf.models.stiffness import ToolDiagonal

    t0 = time.perf_counter()
    cal, r, robot = prep.calibration, prep.tool_radius, Robot()
    runs = {n: run for n, (run, _) in results.items()}
    metrics = {"variants": {n: m for n, (_, m) in results.items()}}
    metrics["variants"] = {n: metrics["variants"][n] for n in opts.variants}
    if "paper" in runs:  # the paper's estimator and ronaf's on the same measured force
        run = runs["paper"]
        F = estimators.measured_force_W(run.q_meas, run.ft_S, robot, prep.plans["none"].dt, 0.03)
        models = {"paper": ToolDiagonal(tuple(cal.k_paper)), "ronaf": compliance_model(cal.model, robot, cal.stiffness)}
        res = estimators.estimate_residuals(run.q_meas, F, run.deflection_W, run.actual_I[:, 2] - r < 0, robot, models)
        metrics["estimator"] = estimators.summary_mm(res)
    target = np.asarray(cal.figures["tre_target_I_mm"]) * MM
    X_IP = prep.X_IP
    true_tre = float(np.linalg.norm(X_IP[:3, :3] @ target + X_IP[:3, 3] - target) / MM)
    metrics["calibration"] = cal.figures | {"patient_true_tre_mm": true_tre, "tre_true_mm": true_tre}
    # the error budget at the bed (docs/SIMULATOR.md): each variant's anatomical rms beside its two
    # terms, the registration's error over the bed (the frame the tracker loop steers to) and the
    # error in that frame (the compensation's: the deflection left, the control; for a variant
    # without the tracker loop also its placement's); the registration's parts by swapping each
    # estimate for the simulated truth
    reg = prep.tuning["registration_budget"]
    metrics["budget"] = {n: {"anatomical_rms_mm": v["anatomical_rms_error_mm"], "registration_rms_mm": reg["rms_over_bed_mm"],
                             "compensation_rms_mm": v["rms_error_mm"]} for n, v in metrics["variants"].items()}
    metrics["registration_budget"] = reg  # the tracker loop's frame (full's), at the bed
    metrics["safety"] = prep.tuning["safety"]  # what the stream ran with: ronaf serve's defaults unless [safety] said otherwise
    metrics["paper_tip"] = {"gain": prep.tuning["paper_tip_gain"], "lambda_max": prep.tuning["paper_tip_lambda_max"],
                            "rule": f"gain x lambda_max <= {STABLE_LOOP}"}
    metrics["sim_time_s"] = float(sum(run.sim_time for n, run in runs.items() if n in streamed(opts.variants)))
    metrics["world"] = as_table(world)
    metrics["seed"] = world.seed
    metrics["config"] = cfg
    metrics["goals"] = judge(metrics)
    # calibration, planning, streaming and scoring (the stages of several seeds overlap)
    metrics["wall_time_s"] = wall_s + time.perf_counter() - t0
    write_results(out, metrics, runs, opts, prep.plans["full"], prep.beds[0], r, drawn)
    return metrics


def navigation_metrics(run, world, X_IP: np.ndarray, r: float) -> dict:
    """The local map's error and the breakthrough figures of one variant (``dryrun.navigation``)."""
    from ronaf.compensation.dryrun.navigation import breakthrough_metrics, map_error

    out = breakthrough_metrics(run.t, run.actual_I, run.detections, run.milled, world, r)
    m = run.map
    out["map_rms_error_mm"], out["map_max_error_mm"] = map_error(m["surface"], m["origin"], float(m["res"]), run.milled, X_IP)
    out["resumes"] = int(run.resumes)
    return out


def registered_placement(world, cal, X_WI_true: np.ndarray, plan, r: float, n_points: int = 8) -> np.ndarray:
    """Where the implant as the system registered it sits in the true implant frame (4x4): the frame
    in which the system's own measurement of the burr (tracker, tool calibration X_MT, patient
    registration X_DI through the DRB) reads the burr where it truly is. Found as a user would check
    a registration, but with the simulator's truth: the unloaded burr held at ``n_points`` of the
    plan's setpoints, each true position (true I) paired with its measured one (as registered). The
    static errors of the chain (the tool calibration's offset, the tracker's volumetric error
    between the tool marker and the DRB, the landmarks' FLE) are the registration's share of the
    error; what is left, the compensation's."""
    from ronaf.compensation.calibration.registration import paired_point
    from ronaf.compensation.sim.experiments import hold_still
    from ronaf.compensation.sim.world import make_cell, still
    from ronaf.models.poses import invert_pose

    cell = make_cell(still(world), X_WI_true)
    X_IW, X_ID = invert_pose(X_WI_true), invert_pose(cal.X_DI)
    cut = np.flatnonzero(plan.p_I[:, 2] < r)  # setpoints in the bed (the burr of radius r in the bone), spread over it
    rows = cut[np.linspace(0, len(cut) - 1, n_points).astype(int)] if len(cut) >= n_points else \
        np.linspace(0, plan.n - 1, n_points).astype(int)
    true_I, meas_P = [], []
    for k in rows:
        q = plan.q[k]
        cell.reset(q)
        _, tools = hold_still(cell, q, 0.4, "tool")
        _, drbs = hold_still(cell, q, 0.4, "patient")
        X_OD = np.mean(drbs, axis=0)
        true_I.append((X_IW @ cell.step(q).X_WT_actual)[:3, 3])
        meas_P.append(np.mean([(X_ID @ invert_pose(X_OD) @ X @ cal.X_MT)[:3, 3] for X in tools], axis=0))
    return paired_point(np.array(true_I), np.array(meas_P)).X_AB


def write_results(out: Path, metrics: dict, runs: dict, opts: DryRunOptions, plan, bed, r: float, drawn=None) -> None:
    """metrics.json and report.html (the variants' traces and maps are written as each variant ends,
    ``stream``)."""
    from ronaf import __version__
    from ronaf.compensation.dryrun.report import report_html
    from ronaf.models.io import atomic_write_text

    metrics["version"] = __version__
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
    atomic_write_text(out / "report.html", report_html(runs, metrics, plan, bed, r, str(opts.shape), drawn))


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON: {type(o).__name__}")
