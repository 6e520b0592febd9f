"""Wall time of a dry run against its simulated time.

    python benchmarks/bench_dryrun.py                 # the default dry run: the whole Soundbridge dummy bed
    python benchmarks/bench_dryrun.py --small         # a 4 mm radius, 1 mm deep bed (about a minute)
    python benchmarks/bench_dryrun.py --jobs 2        # two variants at a time (default: all at once)

Prints the wall time of each phase (calibration and planning, streaming, scoring and report), the
simulated milling time of all variants, their ratio (goal for the default: the whole bed in under
60 s), and the cost per simulated 4 ms cycle. Then the lockstep alone on the run's full plan, per
cycle, with the streamer and the cell on one shared zenoh session (the dry run's default) and on
two sessions connected over loopback, side by side. The dry run's own figures (errors, forces) are
in the metrics.json it writes; see the README.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def small_bed(d: Path) -> Path:
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2e-3, 4e-3, 4e-3, 128).translate((0, 0, -1e-3)))
    mesh.apply_scale(1e3)
    mesh.export(d / "small.stl")
    return d / "small.stl"


def lockstep_per_cycle(plan_dir: Path, shared: bool, n: int = 3000) -> float:
    """Wall time (s) per lockstep cycle (cell step, messages, streamer cycle) over n cycles of the
    plan from its start, on the default simulated world."""
    import socket

    from ronaf.compensation.dryrun import lockstep, world
    from ronaf.compensation.online.settings import CorrectorConfig
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.online.safety import SafetyLimits
    from ronaf.compensation.service.wire import Command
    from ronaf.models.robot import Robot

    plan = StreamPlan.from_dir(plan_dir)
    truth = world.world_params({})
    X = world.true_X_WI(Robot())
    cell, _ = world.variant_cell(plan, truth, X, "bone", 2.25e-3)
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    ls = lockstep.Lockstep(plan, cell, CorrectorConfig(limits=SafetyLimits(dt=plan.dt, envelope_margin=2e-3)), port, shared_session=shared)
    try:
        for k in range(200):  # warm up (kernels, caches)
            ls.cycle(Command.START if k == 0 else None)
        t0 = time.perf_counter()
        for _ in range(n):
            ls.cycle()
        return (time.perf_counter() - t0) / n
    finally:
        ls.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="a small bed instead of the whole dummy")
    ap.add_argument("--jobs", type=int, default=None, help="variants at a time (default: all, as ronaf dry-run)")
    ap.add_argument("--out", type=Path, default=None, help="keep the dry run's output here (default: a temporary folder)")
    args = ap.parse_args()
    from ronaf.compensation.cli.main import main as ronaf

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        out = args.out or d / "run"
        argv = ["dry-run", str(small_bed(d)) if args.small else "dummy", "--out", str(out)]
        if args.jobs:
            argv += ["--jobs", str(args.jobs)]
        t0 = time.perf_counter()
        assert ronaf(argv) == 0
        wall = time.perf_counter() - t0
        m = json.loads((out / "metrics.json").read_text())
        per_cycle = {shared: lockstep_per_cycle(out / "plan-full", shared) for shared in (True, False)}
    sim = m["sim_time_s"]
    cycles = sim / 0.004
    print(f"\nmachine: {os.cpu_count()} cores; shape: {'small bed' if args.small else 'Soundbridge dummy'}; "
          f"jobs: {args.jobs or 'all variants'}")
    print(f"wall time        {wall:8.1f} s  (dry-run's own figure {m['wall_time_s']:.1f} s)")
    print(f"simulated        {sim:8.1f} s  over {len(m['variants'])} variants ({cycles:.0f} cycles of 4 ms)")
    print(f"sim / wall       {sim / wall:8.2f}  (faster than real time when > 1)")
    print(f"wall per cycle   {wall / cycles * 1e3:8.3f} ms  (all phases, over all variants)")
    for name, v in m["variants"].items():
        print(f"  {name:8s} milled {v['milling_time_s']:7.1f} s, {v['final_state']}")
    print("lockstep alone, 3000 cycles of the full plan (one job):")
    print(f"  one shared zenoh session (default) {per_cycle[True] * 1e3:6.3f} ms per cycle")
    print(f"  two sessions over loopback         {per_cycle[False] * 1e3:6.3f} ms per cycle")


if __name__ == "__main__":
    main()
