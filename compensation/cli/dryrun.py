"""``ronaf dry-run``: calibrate, plan and stream the variants against the simulated cell, for one seed or several; report."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import threading
from pathlib import Path

from ronaf.models.errors import RonafValueError

MARKER = ".ronaf-dry-run"  # in every directory a dry run wrote: only such a directory is replaced


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Mill an implant bed on the simulated RX90: calibrate (tool, robot-tracker, stiffness, patient) with the "
                     "simulated sensors, plan with what was identified, stream it five ways (none, paper, paper-tip, precomp, "
                     "full) through the service's corrector in lockstep with the simulated cell, compiled and faster than "
                     "real time, and write metrics.json, "
                     "report.html, the traces and each variant's local map (maps/, docs/NAVIGATION.md). The simulated world "
                     "(docs/SIMULATOR.md) is not built from ronaf's models: an uncalibrated "
                     "arm, its own compliance and cutting law, sensors with their datasheet errors. With --seeds N the whole "
                     "run is repeated on N noise realisations and the figures are reported as median, "
                     "95th percentile and worst.")
    p.add_argument("shape", nargs="?", default="dummy", help="implant mesh, or 'dummy' (default: the Soundbridge-like body)")
    p.add_argument("--units", choices=("mm", "m"), default=None, help="units of the mesh file (default mm)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML with [sim] (world = ideal|realistic|harsh and any of its parameters, seed, seeds; "
                        "docs/SIMULATOR.md; thin_spots for a skull thinner than the plan knows), [safety], [corrector] and "
                        "[breakthrough] (the stream's settings, as for ronaf serve), "
                        "[plan] (the options of ronaf plan, e.g. layer_depth_mm = 1.0) and [registration] (touch_points: the "
                        "robot's touches of the bone after the landmarks, 8; 0 for the landmarks alone); with --realtime "
                        "also [zenoh] (e.g. the "
                        "streamer's table of ronaf certs config, with a tls/ --listen)")
    p.add_argument("--out", type=Path, default=Path("ronaf-dry-run"), metavar="DIR",
                   help="output directory (default ./ronaf-dry-run); an earlier dry run there is replaced whole")
    p.add_argument("--variants", default="none,paper,paper-tip,precomp,full",
                   help="comma-separated subset to run (default all five)")
    p.add_argument("--world", choices=("ideal", "realistic", "harsh"), default=None,
                   help="the simulated world's preset (overrides [sim] world; default realistic)")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="the simulated world's realisation (overrides [sim] seed; default 0); with --seeds the first")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="run N seeds (from --seed on) and report each metric's median, 95th percentile and "
                        "worst (or list them as "
                        "[sim] seeds = [...])")
    p.add_argument("--realtime", action="store_true",
                   help="run at wall-clock pace, the cell and the streamer ticking on their own threads, the streamer "
                        "listening on --listen so another process can watch ronaf/<cell>/... (variants one after another)")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT", help="with --realtime (default %(default)s)")
    p.add_argument("--cell", default="ronaf", metavar="NAME", help="with --realtime: the key prefix ronaf/NAME (default ronaf)")
    p.add_argument("--wire", choices=("ronaf", "ros2"), default=None,
                   help="with --realtime: the wire profile of the cell and the streamer (default: [wire] profile, else "
                        "ronaf); ros2 puts them on the ROS 2 topics of docs/ROS2.md, for RViz or Foxglove to watch")
    p.add_argument("--robot", choices=("rsi", "staubli"), default=None,
                   help="with --realtime: the simulated cell behind a KUKA RSI or a Staubli VAL3 interface (played by the "
                        "cell) with ronaf robot rsi / staubli's bridge in front of it, the whole chain as on the arm")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes the seeds' stages (calibration and planning, each variant, scoring) are spread "
                        "over (default: one per core; 1: everything in this process). The results do not depend on it")


def seeds_of(args: argparse.Namespace, sim: dict) -> list[int]:
    """The seeds to run: --seeds N from --seed (or [sim] seed, or 0) on; else [sim] seeds; else one."""
    first = args.seed if args.seed is not None else int(sim.get("seed", 0))
    if args.seeds is not None:
        if args.seeds < 1:
            raise RonafValueError(f"--seeds must be >= 1, got {args.seeds}")
        return [first + i for i in range(args.seeds)]
    listed = sim.get("seeds")
    if listed is not None and args.seed is None:
        if not isinstance(listed, list) or not listed or not all(isinstance(s, int) and s >= 0 for s in listed):
            raise RonafValueError(f"[sim] seeds must be a non-empty list of integers >= 0, got {listed!r}")
        return list(dict.fromkeys(listed))
    return [first]


def _staging(out: Path) -> Path:
    """A fresh directory beside ``out`` that becomes it when the run succeeds. Refuses an ``out``
    that holds something other than an earlier dry run (nothing of the user's is deleted)."""
    if out.exists():
        if not out.is_dir():
            raise RonafValueError(f"--out {out}: exists and is not a directory")
        if any(out.iterdir()) and not ((out / MARKER).exists() or (out / "metrics.json").exists()):
            raise RonafValueError(f"--out {out}: the directory holds files that are not a dry run's; "
                                  "give an empty or new directory")
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    (stage / MARKER).write_text("written by ronaf dry-run; the next dry run into this directory replaces it whole\n")
    return stage


def _terminated(stage: Path):
    """SIGTERM during a run: stop the worker processes, remove the half-written directory and end at
    once."""

    def handler(signum, frame) -> None:
        import multiprocessing

        workers = multiprocessing.active_children()
        for w in workers:  # first the workers, which may still be writing into the stage
            w.kill()
        for w in workers:
            w.join(timeout=5)
        shutil.rmtree(stage, ignore_errors=True)
        os._exit(128 + signum)

    return handler


def _publish(stage: Path, out: Path) -> None:
    """Replace ``out`` by ``stage`` (two renames; the old run is removed after)."""
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        out.rename(old)
    stage.rename(out)
    shutil.rmtree(old, ignore_errors=True)


def run(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.sim.simworld import world_params

    if args.jobs is not None and args.jobs < 1:
        raise RonafValueError(f"--jobs must be >= 1, got {args.jobs}")
    cfg = read_config(args.config) if args.config else {}
    sim = dict(cfg.get("sim", {}))
    seeds = seeds_of(args, sim)
    if args.world is not None:
        sim["world"] = args.world
    worlds = [world_params(sim | {"seed": s}) for s in seeds]  # every seed's world checked before anything runs
    from ronaf.compensation.dryrun.pool import start_pool, workers

    n = workers(args.realtime, args.jobs)
    pool = start_pool(n) if n > 1 else None  # the workers import while this process does
    try:
        return _run(args, cfg, worlds, pool)
    finally:
        if pool is not None:
            pool[0].shutdown(wait=False, cancel_futures=True)


def _run(args: argparse.Namespace, cfg: dict, worlds: list, pool) -> int:
    from ronaf.compensation.dryrun.runner import DryRunOptions, check_variants

    wire = None
    if args.realtime:
        from ronaf.compensation.service.profiles import WireProfile
        from ronaf.models.robot import Robot

        names = () if cfg.get("ros2", {}).get("joint_names") else Robot().joint_names
        wire = WireProfile.from_config(cfg, args.wire, args.cell, names)
    elif args.wire is not None or args.robot is not None:
        raise RonafValueError(f"{'--wire' if args.wire else '--robot'} needs --realtime (the lockstep dry run speaks "
                              "ronaf's own wire in one process)")
    opts = DryRunOptions(str(args.shape), args.units, check_variants(args.variants), args.realtime, args.listen,
                         args.cell, args.jobs, wire, str(args.config) if args.config and "zenoh" in cfg else None, args.robot)
    out = Path(args.out)
    stage = _staging(out)
    main_thread = threading.current_thread() is threading.main_thread()  # only there can a handler be set
    previous = signal.signal(signal.SIGTERM, _terminated(stage)) if main_thread else None  # a kill leaves nothing half-written
    try:
        from ronaf.compensation.dryrun.progress import Progress
        from ronaf.compensation.dryrun.runner import run_seeds

        per_seed = run_seeds(opts, cfg, worlds, stage, Progress("dry run" if len(worlds) == 1 else f"{len(worlds)} seeds"),
                             pool)
        if len(worlds) > 1:
            _write_summary(stage, per_seed, worlds, opts)
        _publish(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    for m in per_seed:
        _print_table(m, opts.variants, f"seed {m['seed']}")
    if len(per_seed) > 1:
        _print_spread(json.loads((out / "metrics.json").read_text()), opts.variants)
    print(f"wrote {out}/metrics.json, {out}/report.html" + (" (and seed-*/ per seed)" if len(per_seed) > 1 else ""))
    return 0


def _write_summary(stage: Path, per_seed: list[dict], worlds: list, opts) -> None:
    from ronaf import __version__
    from ronaf.compensation.dryrun.goals import judge_seeds, registration_spread, spread
    from ronaf.compensation.dryrun.report import summary_html
    from ronaf.compensation.sim.simworld import as_table
    from ronaf.models.io import atomic_write_text

    world = as_table(worlds[0])
    world.pop("seed")
    summary = {"version": __version__, "seeds": [w.seed for w in worlds], "world": world, "spread": spread(per_seed),
               "registration_budget": registration_spread(per_seed),
               "goals": judge_seeds(per_seed), "config": per_seed[0]["config"],
               "wall_time_s": float(sum(m["wall_time_s"] for m in per_seed)),
               "per_seed": {str(m["seed"]): f"seed-{m['seed']}/metrics.json" for m in per_seed}}
    atomic_write_text(stage / "metrics.json", json.dumps(summary, indent=2) + "\n")
    atomic_write_text(stage / "report.html", summary_html(summary, per_seed, opts.variants, str(opts.shape)))


# the patient's figures first (against the bed where it truly is), then the same in the frame the
# system registered (the compensation's share), the lag behind the setpoint, the force, the time
_COLS = ("anatomical_max_error_mm", "anatomical_rms_error_mm", "anatomical_max_overcut_mm", "max_error_mm", "rms_error_mm",
         "max_overcut_mm", "max_tracking_error_mm", "max_force_n", "milling_time_s")
_HEAD = {"anatomical_max_error_mm": "anat max", "anatomical_rms_error_mm": "anat rms", "anatomical_max_overcut_mm": "anat over",
         "max_error_mm": "reg max", "rms_error_mm": "reg rms", "max_overcut_mm": "reg over", "max_tracking_error_mm": "track max",
         "max_force_n": "force N", "milling_time_s": "time s"}
_LEGEND = ("anat: against the bed where it truly is in the bone (mm); reg: in the implant frame as the system registered it "
           "(the compensation's share); track: behind the same cycle's setpoint")


def _print_table(m: dict, variants, title: str) -> None:
    print(f"{title}: {m['world']['world']} world; {_LEGEND}")
    print(f"{'variant':13s} " + " ".join(f"{_HEAD[c]:>9s}" for c in _COLS) + "  outcome")
    for name in variants:
        v = m["variants"][name]
        print(f"{name:13s} " + " ".join(f"{v[c]:9.3f}" for c in _COLS) + f"  {v['final_state']}"
              + (f" ({v['stop_reason']}: {v.get('stop_said', '')})" if v["final_state"] != "finished" else ""))
    cal = m.get("calibration", {})
    if "tre_true_mm" in cal and "tre_predicted_95_mm" in cal:
        how = (f"landmarks and {cal['touch_points']} bone touches" if cal.get("touch_points") else "landmarks")
        print(f"registration at the bed ({how}): predicted TRE {cal['tre_predicted_rms_mm']:.3f} mm rms, 95 % within "
              f"{cal['tre_predicted_95_mm']:.3f} mm (depth sd {cal['tre_predicted_depth_sd_mm']:.3f}); true "
              f"{cal['tre_true_mm']:.3f} mm (the whole chain: tool, tracker, landmarks, touches)"
              + ("; WARNING: the true TRE is over the predicted 95 % bound" if cal["tre_true_mm"] > cal["tre_predicted_95_mm"]
                 else ""))
    reg = m.get("registration_budget")
    if reg:
        full = m["budget"].get("full")
        print(f"budget at the bed: registration {reg['at_bed_mm']:.3f} mm in the tracker loop's frame, of which the tool "
              f"calibration adds {reg['tool_calibration_mm']:.3f}, the patient registration "
              f"{reg['patient_registration_mm']:.3f}, "
              f"the tracker {reg['tracker_mm']:.3f} mm; {reg['rms_over_bed_mm']:.3f} mm rms over the bed"
              + (f" (full: {full['anatomical_rms_mm']:.3f} mm rms anatomical, {full['compensation_rms_mm']:.3f} as registered)"
                 if full else ""))
    pt = m.get("paper_tip")
    if pt:
        print(f"paper-tip gain {pt['gain']:.3f} (largest loop eigenvalue {pt['lambda_max']:.3f}; {pt['rule']}); "
              f"envelope margin {m.get('safety', {}).get('envelope_margin_mm')} mm")
    e = m.get("estimator")
    if e:
        print(f"deflection estimate residual rms: paper {e['paper']['rms_mm']:.3f} mm, ronaf {e['ronaf']['rms_mm']:.3f} mm "
              f"(uncorrected {e['uncorrected']['rms_mm']:.3f} mm)")
    failed = [g["goal"] for g in m["goals"] if not g["passed"]]
    print(f"goals: {len(m['goals']) - len(failed)}/{len(m['goals'])} met" + (f"; missed: {'; '.join(failed)}" if failed else ""))
    print(f"wall time {m['wall_time_s']:.1f} s for {m['sim_time_s']:.1f} s simulated (calibration, "
          f"planning, streaming, scoring)")


def _print_spread(summary: dict, variants) -> None:
    s = summary["spread"]
    print(f"over seeds {summary['seeds']}: median / p95 / worst; {_LEGEND}")
    print(f"{'variant':13s} " + " ".join(f"{_HEAD[c]:>23s}" for c in _COLS))
    for name in variants:
        print(f"{name:13s} " + " ".join(f"{s[name][c]['median']:7.3f}/{s[name][c]['p95']:7.3f}/{s[name][c]['worst']:7.3f}"
                                         for c in _COLS))
    rb = summary.get("registration_budget")
    if rb:
        print("registration at the bed (median / worst over the seeds): " + ", ".join(
            f"{k.removesuffix('_mm').replace('_', ' ')} {v['median']:.3f}/{v['worst']:.3f} mm" for k, v in rb.items()))
    for g in summary["goals"]:
        print(f"{'met ' if g['passed'] else 'MISSED'} {g['goal']}: {g['value']:.3f} {g['op']} {g['target']} "
              f"({g['over_seeds']}; median {g['median']:.3f}, worst {g['worst']:.3f})")
