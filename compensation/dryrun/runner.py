"""One seed of a dry run: calibrate on the simulated cell, plan with what was identified, stream the variants (each in a worker process), score them and write the results."""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ronaf.compensation.precomp.job import PlanJob, make_plan_dir, path_points, progress_lines
from ronaf.models.errors import RonafValueError

MM = 1e-3
VARIANTS = ("none", "paper", "paper-tip", "precomp", "full")


@dataclass(frozen=True)
class DryRunOptions:
    """What a dry run is asked for: the implant shape (a mesh path or 'dummy') and its units, the
    variants, and for a wall-clock run the endpoint and cell name the streamer uses and the wire
    profile it and the cell speak (None: ronaf's own)."""

    shape: str = "dummy"
    units: str | None = None
    variants: tuple[str, ...] = ("none", "paper", "paper-tip", "precomp", "full")
    realtime: bool = False
    listen: str = "tcp/127.0.0.1:7447"
    cell: str = "ronaf"
    jobs: int | None = None
    wire: object = None  # a WireProfile, with --realtime
    zenoh_config: str | None = None  # with --realtime: the file whose [zenoh] table both sessions take (TLS, access control)


_PROGRESS = None  # in a worker: the run's shared progress array (one slot per variant, 0..1)


def _worker_init(parent_pid: int, progress=None) -> None:
    """In each worker process: exit when the dry run that started it is gone (killed, or crashed),
    instead of milling on for minutes with nobody to read the result; keep the progress array."""
    global _PROGRESS
    _PROGRESS = progress

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="ronaf-parent-watch").start()


def make_pool(workers: int, progress=None):
    """Spawned worker processes (no inherited threads or zenoh sessions) that end with this one."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(), progress))


class _Slot:
    """``shared[name] = frac`` for variant_job, into the worker's slot of the progress array."""

    def __init__(self, i: int) -> None:
        self.i = i

    def __setitem__(self, name: str, frac: float) -> None:
        _PROGRESS[self.i] = frac


def _variant_in_worker(i: int, *args):
    from ronaf.compensation.dryrun.lockstep import variant_job

    return variant_job(*args, shared=_Slot(i))


def ready() -> None:
    """A worker's first task: it exists, and has imported what the plans and variants need."""
    import ronaf.compensation.dryrun.lockstep  # noqa: F401
    import ronaf.compensation.precomp.job  # noqa: F401


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def variant_configs(base, k_paper: tuple, X_MT, X_DI) -> dict:
    """The variants' corrector settings from ``base`` (the config's [safety] and [corrector]):

    - none: the uncompensated plan, no online correction (the plan's force-limited feeds and the
      stream's feed override only);
    - paper: the paper's system, which corrects the position *estimate*, not the tip: the same stream
      as none (its row adds the paper's estimator, ``dryrun.estimators``);
    - paper-tip: the paper's next step, the tip corrected online from the measured force through the
      paper's diagonal stiffness k_paper (N/m), with full's filters, release and safety settings;
    - precomp: ronaf's pre-compensated plan alone;
    - full: the pre-compensated plan with the online corrections ([corrector]'s force correction,
      "scale" by default, and the tracker loop with the calibration X_MT, X_DI)."""
    from ronaf.models.stiffness import ToolDiagonal

    off = replace(base, use_force=False, X_MT=None, X_DI=None)
    return {"none": off, "paper": off,
            "paper-tip": replace(base, use_force=True, X_MT=None, X_DI=None, model=ToolDiagonal(tuple(k_paper)),
                                 force_correction="measured"),
            "precomp": off, "full": replace(base, use_force=True, X_MT=X_MT, X_DI=X_DI)}


def _plan_job(shape, units, compensation: str, stiffness, placement, plan_cfg: dict) -> PlanJob:
    """One of the dry run's plans: the [plan] table's options (``ronaf plan``'s) and the calibration's files."""
    job = PlanJob.from_options(dict(plan_cfg), "[plan]")
    return job.with_(shape=shape, units=units, compensation=compensation, stiffness=stiffness, placement=placement)


class _Prefixed:
    """A text stream that starts every line with a label (two plans report at the same time)."""

    def __init__(self, stream, label: str) -> None:
        self.stream, self.label, self.at_start = stream, label, True

    def write(self, text: str) -> int:
        for part in text.splitlines(keepends=True):
            if self.at_start:
                self.stream.write(self.label)
            self.stream.write(part)
            self.at_start = part.endswith("\n")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False  # progress as whole lines: a live counter would interleave with the other plan's


def _make_plan(job: PlanJob, out: Path, picture: bool):
    """``make_plan_dir`` in a worker process (one of the dry run's two plans), its report lines
    labelled with the plan's name; returns the plan as the streamer reads it from the directory
    written."""
    from ronaf.compensation.precomp.plandir import StreamPlan

    sys.stderr = _Prefixed(sys.__stderr__, f"{Path(out).name:10s} ")
    make_plan_dir(job, out, picture=picture, progress=progress_lines("pre-compensating"))
    return StreamPlan.from_dir(out)


def _log(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def calibrate_and_plan(opts: DryRunOptions, cfg: dict, world, X_WI_true, out: Path, pool):
    """1. calibrate on the simulated cell (the path's geometry in I, which does not depend on the
    calibration, gives the landmarks); 2. the two plans with what was identified, the uncompensated
    and the one pre-compensated with the model the calibration chose, at the same time in two
    processes. Returns (calibration, plans by name, (plan, corrector config) by variant)."""
    from ronaf.compensation.dryrun.calibrate import calibrate
    from ronaf.compensation.online.config import corrector_config
    from ronaf.models.io import atomic_write_text

    plan_cfg = dict(cfg.get("plan", {}))
    _log(f"calibrating on the simulated cell ({world.world} world, seed {world.seed}) ...")
    bed_I = path_points(_plan_job(opts.shape, opts.units, "none", None, None, plan_cfg))
    cal = calibrate(world, X_WI_true, bed_I, _log)
    atomic_write_text(out / "stiffness.json", json.dumps(cal.stiffness, indent=2) + "\n")
    atomic_write_text(out / "placement.json", json.dumps({"X_WI": cal.X_WI.tolist()}, indent=2) + "\n")
    atomic_write_text(out / "calibration.json", json.dumps({"X_MT": cal.X_MT.tolist(), "X_DI": cal.X_DI.tolist(),
                                                            "X_WO": cal.X_WO.tolist()}, indent=2) + "\n")
    _log(f"planning with the identified stiffness ({cal.model} model) and the registered placement ...")
    jobs = {"none": (_plan_job(opts.shape, opts.units, "none", None, out / "placement.json", plan_cfg), out / "plan-none", False),
            "full": (_plan_job(opts.shape, opts.units, cal.model, out / "stiffness.json", out / "placement.json", plan_cfg),
                     out / "plan-full", True)}
    futures = {name: pool.submit(_make_plan, *a) for name, a in jobs.items()}
    plans = {name: f.result() for name, f in futures.items()}
    # the envelope protects the dura; to compare the variants to the end the dry run widens it to
    # 2 mm unless [safety] envelope_margin_mm says otherwise (the real default is 0.5 mm)
    cfg = dict(cfg)
    cfg["safety"] = {"envelope_margin_mm": 2.0} | dict(cfg.get("safety", {}))
    cc = variant_configs(corrector_config(cfg, None), tuple(cal.k_paper), cal.X_MT, cal.X_DI)
    uncompensated = ("none", "paper", "paper-tip")
    return cal, plans, {name: (plans["none" if name in uncompensated else "full"], cc[name]) for name in cc}


def streamed(variants) -> list[str]:
    """The variants that need a stream of their own: paper is none's stream (the same plan and
    settings on the same world give the same run), unless none is not asked for."""
    return [v for v in variants if not (v == "paper" and "none" in variants)]


def _run_parallel(pool, progress, names, configs, world, X_WI_true, material, r, bar) -> dict:
    """Each variant in a worker process of ``pool`` (one slot of ``progress`` per variant), each with
    its own embedded zenoh session (see Lockstep)."""
    from concurrent.futures import ALL_COMPLETED, wait

    for i in range(len(names)):
        progress[i] = 0.0
    futures = {name: pool.submit(_variant_in_worker, i, name, configs[name][0], world, X_WI_true, configs[name][1],
                                 material, r) for i, name in enumerate(names)}
    while not all(f.done() for f in futures.values()):
        wait(futures.values(), timeout=0.5, return_when=ALL_COMPLETED)  # back at once when the last one ends
        bar.show(sum(progress[i] * configs[n][0].duration for i, n in enumerate(names)),
                 " ".join(f"{n} {100 * progress[i]:.0f}%" for i, n in enumerate(names)))
    return {name: f.result() for name, f in futures.items()}


def stream_variants(opts: DryRunOptions, configs, world, X_WI_true, material, r, pool, shared_progress, bar) -> dict:
    """3. stream each variant (in lockstep, in the pool's workers; or one after another at wall-clock
    pace with ``opts.realtime``)."""
    from ronaf.compensation.dryrun.lockstep import run_variant_realtime

    names = streamed(opts.variants)
    bar.start(sum(configs[n][0].duration for n in names))
    _log(f"streaming {len(names)} variants " + (f"over zenoh at wall-clock pace on {opts.listen}, cell {opts.cell!r}, wire "
                                                 f"{getattr(opts.wire, 'name', 'ronaf')} ..." if opts.realtime else "in lockstep ..."))
    if not opts.realtime:
        runs = _run_parallel(pool, shared_progress, names, configs, world, X_WI_true, material, r, bar)
    else:
        runs, done = {}, 0.0
        for name in names:
            p, c = configs[name]
            runs[name] = run_variant_realtime(name, p, world, X_WI_true, c, opts.listen, opts.cell,
                                              lambda frac, p=p, d=done, n=name: bar.show(d + frac * p.duration, n),
                                              material, r, wire=opts.wire, zenoh_config=opts.zenoh_config)
            done += p.duration
    bar.close()
    if "paper" in opts.variants and "paper" not in runs:
        runs["paper"] = replace(runs["none"], name="paper")
    return runs


def run_seed(opts: DryRunOptions, cfg: dict, world, out: Path, pool, shared_progress, bar) -> dict:
    """Calibrate, plan, stream and score one seed of the world into ``out``; returns its metrics."""
    from concurrent.futures import ThreadPoolExecutor

    from ronaf.compensation.calibration.files import compliance_model
    from ronaf.compensation.dryrun import estimators
    from ronaf.compensation.dryrun.goals import judge
    from ronaf.compensation.dryrun.scoring import Bed, score
    from ronaf.compensation.sim.world import true_X_WI
    from ronaf.models.robot import Robot
    from ronaf.compensation.sim.simworld import as_table
    from ronaf.models.stiffness import ToolDiagonal

    t_wall = time.perf_counter()
    robot = Robot()
    X_WI_true = true_X_WI(robot)
    cal, plans, configs = calibrate_and_plan(opts, cfg, world, X_WI_true, out, pool)
    meta = json.loads((out / "plan-full" / "plan.json").read_text())
    r, material = meta["tool"]["radius"], meta["material"]
    X_IP = registered_placement(world, cal, X_WI_true, plans["full"], r)
    with ThreadPoolExecutor(max_workers=2) as helper:  # while streaming: the beds, and matplotlib's import
        beds = [helper.submit(Bed.of, plans["full"], r, X) for X in (X_IP, None)]
        helper.submit(_import_pyplot)
        runs = stream_variants(opts, configs, world, X_WI_true, material, r, pool, shared_progress, bar)
        registered, true = (b.result() for b in beds)
    metrics = {"variants": {name: score(runs[name], registered, true, r) for name in opts.variants}}
    for name in opts.variants:
        metrics["variants"][name]["stop_reason"] = runs[name].reason
        metrics["variants"][name] |= navigation_metrics(runs[name], world, X_IP, r)
    if "paper" in runs:  # the paper's estimator and ronaf's on the same measured force
        run = runs["paper"]
        F = estimators.measured_force_W(run.q_meas, run.ft_S, robot, plans["none"].dt, 0.03)
        models = {"paper": ToolDiagonal(tuple(cal.k_paper)), "ronaf": compliance_model(cal.model, robot, cal.stiffness)}
        res = estimators.estimate_residuals(run.q_meas, F, run.deflection_W, run.actual_I[:, 2] - r < 0, robot, models)
        metrics["estimator"] = estimators.summary_mm(res)
    target = np.asarray(cal.figures["tre_target_I_mm"]) * MM
    true_tre = float(np.linalg.norm(X_IP[:3, :3] @ target + X_IP[:3, 3] - target) / MM)
    metrics["calibration"] = cal.figures | {"patient_true_tre_mm": true_tre}
    metrics["wall_time_s"] = time.perf_counter() - t_wall  # calibration, planning, streaming and scoring
    metrics["sim_time_s"] = float(sum(run.sim_time for n, run in runs.items() if n in streamed(opts.variants)))
    metrics["world"] = as_table(world)
    metrics["seed"] = world.seed
    metrics["config"] = cfg
    metrics["goals"] = judge(metrics)
    write_results(out, metrics, runs, opts, plans["full"], registered, r)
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
    from ronaf.compensation.sim.experiments import hold_still
    from ronaf.compensation.calibration.registration import paired_point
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


def _import_pyplot() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401


def write_results(out: Path, metrics: dict, runs: dict, opts: DryRunOptions, plan, bed, r: float) -> None:
    """metrics.json, the traces (compressed on the other core: zlib lets go of the GIL) and report.html."""
    from concurrent.futures import ThreadPoolExecutor

    from ronaf import __version__
    from ronaf.compensation.dryrun.lockstep import save_trace
    from ronaf.compensation.dryrun.report import report_html
    from ronaf.compensation.online.localmap import save_arrays, save_picture
    from ronaf.models.io import atomic_write_text

    metrics["version"] = __version__
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
    with ThreadPoolExecutor(max_workers=2) as ex:
        saved = [ex.submit(save_trace, runs[name], out / "traces" / f"{name}.npz") for name in opts.variants]
        saved += [ex.submit(save_arrays, runs[name].map, out / "maps" / f"{name}.npz") for name in opts.variants]
        atomic_write_text(out / "report.html", report_html(runs, metrics, plan, bed, r, str(opts.shape)))
        for name in opts.variants:  # pyplot on this thread only
            save_picture(runs[name].map, out / "maps" / f"{name}.png", f"local map ({name})")
        for f in saved:
            f.result()


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON: {type(o).__name__}")


def check_variants(text: str) -> tuple[str, ...]:
    """The --variants list, checked."""
    variants = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise RonafValueError(f"--variants: unknown {bad or 'empty list'} (known: {', '.join(VARIANTS)})")
    return tuple(v for v in VARIANTS if v in variants)  # in the table's order
