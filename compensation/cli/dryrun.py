"""``ronaf dry-run``: calibrate, plan and stream four ways against the simulated cell; report."""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

from ronaf.compensation.precomp.job import PlanJob, make_plan_dir, path_points
from ronaf.models.errors import RonafValueError

MM = 1e-3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Mill an implant bed on the simulated RX90: calibrate (stiffness, tool, robot-tracker, patient) with the "
                     "simulated sensors, plan with what was identified, stream it four ways (none, paper, precomp, full) through "
                     "the service over embedded zenoh, faster than real time, and write metrics.json and report.html.")
    p.add_argument("shape", nargs="?", default="dummy", help="implant mesh, or 'dummy' (default: the Soundbridge-like body)")
    p.add_argument("--units", choices=("mm", "m"), default=None, help="units of the mesh file (default mm)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML with [sim] (seed, force_scale, compliance_scale, tracker_noise_mm, drift_mm, drift_time_s), "
                        "[safety] and [corrector] (the stream's settings, as for ronaf serve) and [plan] (flags of ronaf plan, "
                        "e.g. layer_depth = 1.0)")
    p.add_argument("--out", type=Path, default=Path("ronaf-dry-run"), metavar="DIR", help="output directory (default ./ronaf-dry-run)")
    p.add_argument("--variants", default="none,paper,precomp,full", help="comma-separated subset to run (default all four)")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="the simulated world's noise realisation (overrides [sim] seed; default 0)")
    p.add_argument("--realtime", action="store_true",
                   help="run at wall-clock pace, the cell and the streamer ticking on their own threads, the streamer "
                        "listening on --listen so another process can watch ronaf/<cell>/... (variants one after another)")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT", help="with --realtime (default %(default)s)")
    p.add_argument("--cell", default="ronaf", metavar="NAME", help="with --realtime: the key prefix ronaf/NAME (default ronaf)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="variants streamed at the same time, each in its own process (default: all of them; the "
                        "lockstep has no deadlines, and the variants differ in length, so sharing the cores finishes soonest)")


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


def _pool(workers: int, progress=None):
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


def _run_parallel(pool, progress, variants, configs, truth, X_WI_true, material, r, bar) -> dict:
    """Each variant in a worker process of ``pool`` (made by ``_pool`` with ``progress``, one slot per
    variant), each with its own embedded zenoh session (see Lockstep); progress comes back through
    shared memory."""
    from concurrent.futures import ALL_COMPLETED, wait

    futures = {name: pool.submit(_variant_in_worker, i, name, configs[name][0], truth, X_WI_true, configs[name][1],
                                 _free_port(), material, r) for i, name in enumerate(variants)}
    shown = 0.0
    while not all(f.done() for f in futures.values()):
        wait(futures.values(), timeout=0.5, return_when=ALL_COMPLETED)  # back at once when the last one ends
        now = sum(progress[i] * configs[n][0].duration for i, n in enumerate(variants))
        if now > shown:
            bar.update(round(now - shown, 2))
            shown = now
        bar.set_postfix_str(" ".join(f"{n} {100 * progress[i]:.0f}%" for i, n in enumerate(variants)))
    return {name: f.result() for name, f in futures.items()}


def variant_configs(base, k: tuple, X_MT, X_DI) -> dict:
    """The four variants' corrector settings from ``base`` (the config's [safety] and [corrector]):
    none and precomp without the online corrections, full with them (the F/T correction as [corrector]
    says, "scale" by default, and the tracker loop with the calibration X_MT, X_DI), paper with the
    paper's diagonal stiffness k (N/m) and its loop on the measured force."""
    from dataclasses import replace

    from ronaf.models.stiffness import ToolDiagonal

    # against a force that depends on where the burr cuts, a measured-force loop also chases the force
    # its own correction causes (a burr pushed into the wall cuts more): the paper's loop filters 30 ms
    # and unwinds no faster than it grows; ronaf's full learns the true-over-predicted force scale and
    # feeds the plan's force forward with it
    paper = {"force_filter_s": 0.03, "release_factor": 1.0, "force_correction": "measured"}
    return {"none": replace(base, use_force=False, X_MT=None, X_DI=None),
            "paper": replace(base, use_force=True, X_MT=None, X_DI=None, model=ToolDiagonal(k), **paper),
            "precomp": replace(base, use_force=False, X_MT=None, X_DI=None),
            "full": replace(base, use_force=True, X_MT=X_MT, X_DI=X_DI)}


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
    written (read here, the two plans' CSVs are parsed at the same time)."""
    from ronaf.compensation.cli.plan import progress_lines
    from ronaf.compensation.precomp.plandir import StreamPlan

    sys.stderr = _Prefixed(sys.__stderr__, f"{Path(out).name:10s} ")
    make_plan_dir(job, out, picture=picture, progress=progress_lines("pre-compensating"))
    return StreamPlan.from_dir(out)


def _ready() -> None:
    """A worker's first task: it exists, and has imported what the plans and variants need."""
    import ronaf.compensation.dryrun.lockstep  # noqa: F401
    import ronaf.compensation.precomp.job  # noqa: F401


def _import_pyplot() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    with ExitStack() as stack:  # the worker pool and the helper thread end with the run
        return _run(args, stack)


def _run(args: argparse.Namespace, stack) -> int:
    from concurrent.futures import ThreadPoolExecutor

    from scipy.spatial import cKDTree

    from ronaf.compensation.dryrun.scoring import planned_bed, score
    from ronaf.compensation.dryrun.world import VARIANTS, SimTruth, true_X_WI
    from ronaf.compensation.service.config import read_config
    from ronaf.models.robot import Robot

    t_wall = time.perf_counter()
    cfg = read_config(args.config) if args.config else {}
    if args.seed is not None:
        cfg = dict(cfg) | {"sim": dict(cfg.get("sim", {})) | {"seed": args.seed}}
    truth = SimTruth.from_config(cfg)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise RonafValueError(f"--variants: unknown {bad} (known: {', '.join(VARIANTS)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    X_WI_true = true_X_WI(Robot())
    # one pool of workers for the plans and then the variants, started now: a spawned worker costs
    # about a second of imports, spent while the calibration runs here; the variants report their
    # progress through a shared array
    import multiprocessing as mp

    n_jobs = 1 if args.realtime else max(1, min(args.jobs or len(variants), len(variants)))
    shared_progress = mp.get_context("spawn").Array("d", len(variants), lock=False)
    pool = stack.enter_context(_pool(max(2, n_jobs), shared_progress))
    for _ in range(max(2, n_jobs)):  # every worker at once, not on demand when the variants start
        pool.submit(_ready)
    cal, plans, configs = _calibrate_and_plan(args, cfg, truth, X_WI_true, out, pool)
    meta = json.loads((out / "plan-full" / "plan.json").read_text())
    r, material = meta["tool"]["radius"], meta["material"]
    tree = cKDTree(plans["full"].p_I)
    helper = stack.enter_context(ThreadPoolExecutor(max_workers=1))  # while streaming:
    bed_later = helper.submit(planned_bed, plans["full"], r)
    helper.submit(_import_pyplot)  # half a second the report would otherwise begin with
    runs = _stream_variants(args, variants, configs, truth, X_WI_true, material, r, n_jobs, pool, shared_progress)
    pool.shutdown(wait=False)  # the workers wind down (about a second) while the run is scored and drawn
    bed = bed_later.result()
    metrics = {"variants": {name: score(runs[name], bed, tree, r) for name in variants}}
    # wall_time_s: calibration, planning, streaming and scoring; the traces and the report follow
    metrics["wall_time_s"] = time.perf_counter() - t_wall
    metrics["sim_time_s"] = float(sum(run.sim_time for run in runs.values()))
    metrics["sim"] = truth.__dict__
    _write_results(out, metrics, runs, variants, plans["full"], bed, r, str(args.shape))
    _print_table(metrics, variants, out)
    return 0


def _calibrate_and_plan(args, cfg: dict, truth, X_WI_true, out: Path, pool):
    """1. calibrate on the simulated cell (the path's geometry in I, which does not depend on the
    calibration, gives the landmarks); 2. the two plans with what was identified, the uncompensated
    and the pre-compensated one, at the same time in two processes (each mostly its own IK pass).
    Returns (calibration, plans by name, (plan, corrector config) by variant)."""
    from ronaf.compensation.dryrun.calibrate import calibrate
    from ronaf.compensation.online.config import corrector_config
    from ronaf.models.io import atomic_write_text

    plan_cfg = dict(cfg.get("plan", {}))
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    log("calibrating on the simulated cell ...")
    bed_I = path_points(_plan_job(args.shape, args.units, "none", None, None, plan_cfg))
    cal = calibrate(truth, X_WI_true, bed_I, log)
    atomic_write_text(out / "stiffness.json", json.dumps(cal.stiffness, indent=2) + "\n")
    atomic_write_text(out / "placement.json", json.dumps({"X_WI": cal.X_WI.tolist()}, indent=2) + "\n")
    atomic_write_text(out / "calibration.json", json.dumps({"X_MT": cal.X_MT.tolist(), "X_DI": cal.X_DI.tolist(),
                                                            "X_WO": cal.X_WO.tolist()}, indent=2) + "\n")
    log("planning with the identified stiffness and the registered placement ...")
    jobs = {"none": (_plan_job(args.shape, args.units, "none", None, out / "placement.json", plan_cfg), out / "plan-none", False),
            "full": (_plan_job(args.shape, args.units, "joint", out / "stiffness.json", out / "placement.json", plan_cfg),
                     out / "plan-full", True)}
    futures = {name: pool.submit(_make_plan, *a) for name, a in jobs.items()}
    plans = {name: f.result() for name, f in futures.items()}
    # the envelope protects the dura; to compare the variants to the end the dry run widens it to
    # 2 mm unless [safety] envelope_margin_mm says otherwise (the real default is 0.5 mm)
    cfg = dict(cfg)
    cfg["safety"] = {"envelope_margin_mm": 2.0} | dict(cfg.get("safety", {}))
    cc = variant_configs(corrector_config(cfg, None), tuple(cal.stiffness["k"]), cal.X_MT, cal.X_DI)
    return cal, plans, {name: (plans["none" if name in ("none", "paper") else "full"], cc[name]) for name in cc}


def _stream_variants(args, variants, configs, truth, X_WI_true, material, r, n_jobs, pool, shared_progress) -> dict:
    """3. stream each variant (in lockstep, n_jobs at a time; or one after another at wall-clock
    pace with --realtime), with a progress bar over the simulated time."""
    from tqdm import tqdm

    from ronaf.compensation.dryrun.lockstep import run_variant, run_variant_realtime

    runs = {}
    total = sum(configs[name][0].duration for name in variants)
    print(f"streaming {len(variants)} variants over embedded zenoh, "
          + (f"at wall-clock pace on {args.listen}, cell {args.cell!r} ..." if args.realtime else f"{n_jobs} at a time ..."),
          file=sys.stderr, flush=True)
    with tqdm(total=round(total, 1), unit="s sim", desc="dry run", file=sys.stderr, disable=None) as bar:
        if n_jobs > 1:
            return _run_parallel(pool, shared_progress, variants, configs, truth, X_WI_true, material, r, bar)
        for name in variants:
            p, c = configs[name]
            done = [0.0]

            def progress(frac, p=p, done=done):
                step = frac * p.duration - done[0]
                if step > 0:
                    bar.update(round(step, 2))
                    done[0] += step

            bar.set_postfix_str(name)
            if args.realtime:
                runs[name] = run_variant_realtime(name, p, truth, X_WI_true, c, args.listen, args.cell, progress, material, r)
            else:
                runs[name] = run_variant(name, p, truth, X_WI_true, c, _free_port(), progress, material, r)
    return runs


def _write_results(out: Path, metrics: dict, runs: dict, variants, plan, bed, r: float, title: str) -> None:
    """metrics.json, the traces (compressed on the other core: zlib lets go of the GIL) and, with all
    four variants, report.html."""
    from concurrent.futures import ThreadPoolExecutor

    from ronaf.compensation.dryrun.lockstep import save_trace
    from ronaf.compensation.dryrun.report import report_html
    from ronaf.compensation.dryrun.world import VARIANTS
    from ronaf.models.io import atomic_write_text

    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    with ThreadPoolExecutor(max_workers=2) as ex:
        saved = [ex.submit(save_trace, runs[name], out / "traces" / f"{name}.npz") for name in variants]
        if all(v in runs for v in VARIANTS):
            atomic_write_text(out / "report.html", report_html(runs, metrics, plan, bed, r, title))
        for f in saved:
            f.result()


def _print_table(metrics: dict, variants, out: Path) -> None:
    cols = ("max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm", "max_overcut_mm", "max_force_n",
            "milling_time_s", "deadline_misses")
    wd = {c: max(15, len(c)) for c in cols}
    print(f"{'variant':8s} " + " ".join(f"{c:>{wd[c]}s}" for c in cols) + "  outcome")
    for name in variants:
        m = metrics["variants"][name]
        print(f"{name:8s} " + " ".join(f"{m[c]:{wd[c]}.3f}" if isinstance(m[c], float) else f"{m[c]:{wd[c]}d}" for c in cols)
              + f"  {m['final_state']}")
    print(f"wall time {metrics['wall_time_s']:.1f} s for {metrics['sim_time_s']:.1f} s simulated; wrote {out}/metrics.json"
          + (f", {out}/report.html" if (out / 'report.html').exists() else ""))
