"""The dry run's speed: per cycle the simulated cell's period, the corrector's cycle and the whole
lockstep, and the wall time of a dry run.

    python benchmarks/bench_dryrun.py                 # the whole Soundbridge dummy; then `ronaf dry-run`, timed
    python benchmarks/bench_dryrun.py --small         # a 4 mm radius, 1 mm deep bed
    python benchmarks/bench_dryrun.py --no-dry-run    # the per-cycle figures only

The lockstep runs ``full`` (every online correction on) on the plan, on the realistic world, and
records each cycle's setpoint and the corrector's input; the cell alone then replays the setpoints
on a fresh cell, the corrector alone the inputs on a fresh corrector (the same run: checked). Each
is timed a block of 64 cycles at a time: per cycle, the median and the 99th percentile over the
blocks, and the mean. The kernels are compiled (or loaded) before anything is timed.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BLOCK = 64


def small_bed(d: Path) -> Path:
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2e-3, 4e-3, 4e-3, 128).translate((0, 0, -1e-3)))
    mesh.apply_scale(1e3)
    mesh.export(d / "small.stl")
    return d / "small.stl"


def kernels():
    """The compiled loops the benchmark times (the product's own cell period and corrector cycle)."""
    from numba import njit

    from ronaf.compensation.dryrun.lockstep import take_sensors
    from ronaf.compensation.online.statemachine import START
    from ronaf.compensation.online.step import corrector_fault, cycle
    from ronaf.compensation.sim.step import X_WD_at, cell_step

    @njit
    def lockstep(cell, stock, cs, cc, plan, inp_a, out_a, w_a, q_set, z_ft, z_vib, d_tr, Q, INP, k0):
        st, cfg, inp, out, w = cs[0], cc[0], inp_a[0], out_a[0], w_a[0]
        c = cell.cell[0]
        k = k0
        for b in range(z_ft.shape[0]):
            if k >= Q.shape[0]:
                break
            Q[k] = q_set
            cell_step(cell, stock, q_set, X_WD_at(c, c.t + c.dt), z_ft[b], z_vib[b], d_tr[b], w)
            take_sensors(inp, w, c.n_ft)
            inp.command = START if k == 1 else 0
            INP[k] = inp
            if cycle(st, cfg, plan, inp, out) != 0:
                corrector_fault(st, cfg, out, st.error)
            if out.sent:
                q_set[:] = out.q
            k += 1
        return k

    @njit
    def world(cell, stock, Q, z_ft, z_vib, d_tr, w_a, k0):
        c = cell.cell[0]
        for b in range(z_ft.shape[0]):
            cell_step(cell, stock, Q[k0 + b], X_WD_at(c, c.t + c.dt), z_ft[b], z_vib[b], d_tr[b], w_a[0])

    @njit
    def corrector(cs, cc, plan, INP, out_a, k0, k1):
        st, cfg, out = cs[0], cc[0], out_a[0]
        for k in range(k0, k1):
            if cycle(st, cfg, plan, INP[k], out) != 0:
                corrector_fault(st, cfg, out, st.error)

    return lockstep, world, corrector


def per_cycle(times: list[float]) -> dict:
    """us per cycle over blocks of BLOCK cycles: median, 99th percentile, mean."""
    t = np.asarray(times) / BLOCK * 1e6
    return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "mean": float(t.mean())}


def cycles(plan_dir: Path, n_max: int) -> dict:
    from ronaf.compensation.online.corrector import Corrector
    from ronaf.compensation.online.safety import SafetyLimits
    from ronaf.compensation.online.settings import CorrectorConfig
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.sim import world as sim_world
    from ronaf.models.jit import warm_up
    from ronaf.models.poses import invert_pose

    plan = StreamPlan.from_dir(plan_dir)
    w = sim_world.world_params({"seed": 0})
    n = min(plan.n, n_max)

    def fresh():
        cell, _ = sim_world.variant_cell(plan, w, plan.X_WI, plan.material, plan.tool_radius)
        cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell.X_TM),
                              X_DI=invert_pose(cell.X_WD0) @ plan.X_WI)
        return cell, Corrector(plan, cell.robot, cfg)

    lockstep, world, corrector = kernels()
    warm_up()
    cell, corr = fresh()
    Q, INP = np.zeros((n, cell.robot.nq)), np.zeros(n, corr._inp.dtype)
    draws = cell.draws.refill(n)
    lockstep(cell.records(), cell.force.stock_arrays(), corr._state.copy(), corr.config, corr.rows, corr._inp.copy(),
             corr._out.copy(), cell._out.copy(), plan.q[0].copy(), *(d[:1] for d in draws), Q[:1].copy(), INP[:1].copy(), 0)
    world(cell.records(), cell.force.stock_arrays(), Q, *(d[:1] for d in draws), cell._out.copy(), 0)  # compiled now
    cell, corr = fresh()  # the run timed
    recs, stock = cell.records(), cell.force.stock_arrays()
    q_set, t_ls, k = plan.q[0].copy(), [], 0
    draws = cell.draws.refill(n)
    while k + BLOCK <= n:
        t0 = time.perf_counter()
        k = lockstep(recs, stock, corr._state, corr.config, corr.rows, corr._inp, corr._out, cell._out, q_set,
                     *(d[k:k + BLOCK] for d in draws), Q, INP, k)
        t_ls.append(time.perf_counter() - t0)
    n = k
    end_state = corr._state.copy()
    cell, corr = fresh()  # the cell alone on the recorded setpoints
    recs, stock = cell.records(), cell.force.stock_arrays()
    draws = cell.draws.refill(n)
    t_w = []
    for k in range(0, n, BLOCK):
        t0 = time.perf_counter()
        world(recs, stock, Q, *(d[k:k + BLOCK] for d in draws), cell._out, k)
        t_w.append(time.perf_counter() - t0)
    corrector(corr._state, corr.config, corr.rows, INP, corr._out, 0, 1)
    cell, corr = fresh()  # the corrector alone on the recorded inputs
    t_c = []
    for k in range(0, n, BLOCK):
        t0 = time.perf_counter()
        corrector(corr._state, corr.config, corr.rows, INP, corr._out, k, k + BLOCK)
        t_c.append(time.perf_counter() - t0)
    same = bool(np.array_equal(corr._state["q"], end_state["q"]))
    return {"cycles": n, "lockstep": per_cycle(t_ls), "cell": per_cycle(t_w), "corrector": per_cycle(t_c), "same": same}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="a 4 mm radius, 1 mm deep bed instead of the dummy")
    ap.add_argument("--cycles", type=int, default=150_000, help="lockstep cycles timed at most (default: the whole plan)")
    ap.add_argument("--no-dry-run", action="store_true", help="skip timing the dry run itself")
    args = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        shape = [str(small_bed(d))] if args.small else []
        subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "plan", *shape, "--out", str(d / "plan"),
                        "--no-picture"], check=True, cwd=root, capture_output=True)
        r = cycles(d / "plan", args.cycles)
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
              f"{'small bed' if args.small else 'Soundbridge dummy'}, full, realistic world, {r['cycles']} cycles")
        print(f"{'us per cycle':24s} {'median':>8s} {'p99':>8s} {'mean':>8s}")
        for k, label in (("cell", "the simulated cell"), ("corrector", "the corrector"), ("lockstep", "the lockstep (both)")):
            v = r[k]
            print(f"{label:24s} {v['median']:8.1f} {v['p99']:8.1f} {v['mean']:8.1f}")
        print(f"the replays reproduce the run: {r['same']}")
        if not args.no_dry_run:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "dry-run", *shape, "--out", str(d / "dr")],
                           check=True, cwd=root, capture_output=True)
            print(f"ronaf dry-run{' ' + shape[0] if shape else ''} (all variants, one seed): "
                  f"{time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
