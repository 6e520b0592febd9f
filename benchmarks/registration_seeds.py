"""The patient registration of the dry run's calibration over many seeds: how far its predicted
95 % bound at the bed is from covering the true error (the frame the tracker loop steers to, found
with the simulated truth as the dry run's ``tre_true_mm`` is), with the robot's touches of the bone
and with the landmarks alone. Calibration only (no milling), the whole dummy's bed.

    python benchmarks/registration_seeds.py --seed 100 --seeds 100 [--jobs 2] [--touch-points 8]

Prints, per registration, the true TRE's median and worst, the predicted bound's median, on how
many seeds the bound covers the true error (with a one-sided 95 % Clopper-Pearson lower bound of
the rate), and the predicted rms TRE's median against the true TRE's rms over the seeds.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def one_seed(args: tuple[int, int]) -> dict[str, float]:
    """The true TRE at the bed's target and the predicted bound (mm), for one seed and touch count."""
    seed, touches = args
    from ronaf.compensation.dryrun.calibrate import TouchOptions, calibrate
    from ronaf.compensation.dryrun.seed import DryRunOptions, plan_job
    from ronaf.compensation.precomp.job import path_points
    from ronaf.compensation.sim.experiments import hold_still
    from ronaf.compensation.sim.simworld import world_params
    from ronaf.compensation.sim.world import make_cell, still, true_X_WI
    from ronaf.models.poses import invert_pose
    from ronaf.models.robot import Robot

    robot = Robot()
    world = world_params({"world": "realistic", "seed": seed})
    X_WI_true = true_X_WI(robot)
    bed = path_points(plan_job(DryRunOptions(), {}))
    cal = calibrate(world, X_WI_true, bed, lambda _: None, TouchOptions(touches), 2.25e-3)
    target = np.asarray(cal.figures["tre_target_I_mm"]) * 1e-3
    # the burr held where the target truly is; the tracker chain's reading of it in the registered I
    cell = make_cell(still(world), X_WI_true)
    q = cell.guide_burr_to((X_WI_true @ np.append(target, 1.0))[:3], robot.X_WT(robot.nominal_q)[:3, :3], robot.nominal_q)
    cell.reset(q)
    _, tools = hold_still(cell, q, 0.4, "tool")
    _, drbs = hold_still(cell, q, 0.4, "patient")
    X_ID = invert_pose(cal.X_DI)
    seen = np.mean([(X_ID @ invert_pose(np.mean(drbs, axis=0)) @ X @ cal.X_MT)[:3, 3] for X in tools], axis=0)
    true_I = (invert_pose(X_WI_true) @ cell.step(q).X_WT_actual)[:3, 3]
    return {"true": float(np.linalg.norm(seen - true_I) * 1e3), "p95": cal.figures["tre_predicted_95_mm"],
            "rms": cal.figures["tre_predicted_rms_mm"]}


def lower_bound(k: int, n: int, level: float = 0.95) -> float:
    """One-sided Clopper-Pearson lower bound of a rate from k of n."""
    from scipy.stats import beta

    return 0.0 if k == 0 else float(beta.ppf(1.0 - level, k, n - k + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=100, help="the first seed (default 100)")
    ap.add_argument("--seeds", type=int, default=100, help="how many seeds (default 100)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--touch-points", type=int, default=8, help="touches of the bone besides the landmarks (default 8)")
    args = ap.parse_args()
    seeds = range(args.seed, args.seed + args.seeds)
    t0 = time.perf_counter()
    for touches in sorted({args.touch_points, 0}, reverse=True):
        with ProcessPoolExecutor(args.jobs) as ex:
            runs = list(ex.map(one_seed, [(s, touches) for s in seeds]))
        true, p95, rms = (np.array([r[k] for r in runs]) for k in ("true", "p95", "rms"))
        k = int(np.sum(true <= p95))
        name = f"landmarks and {touches} touches" if touches else "landmarks alone"
        print(f"{name:28s} true TRE at the bed {np.median(true):.3f} (worst {true.max():.3f}) mm; predicted 95 % bound "
              f"median {np.median(p95):.3f} mm; covered on {k} of {len(runs)} seeds (rate >= {lower_bound(k, len(runs)):.2f} "
              f"at 95 %); bound / true medians {np.median(p95) / np.median(true):.2f}; predicted rms median "
              f"{np.median(rms):.3f} mm, over the true TRE's rms {np.median(rms) / np.sqrt(np.mean(true**2)):.2f}")
    print(f"seeds {seeds.start}-{seeds.stop - 1}, {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
