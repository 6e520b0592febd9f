"""The paper's next step (paper-tip: the tip corrected online from the measured force through the
paper's diagonal stiffness) over its gain and rate limit, on the test bed (examples/small_bed.stl
with examples/dry-run.toml), against the loop gain computed from the parameters.

    python benchmarks/sweep_paper_tip.py [--seeds 1,2,3] [--gains 0.25,0.5,0.75,1] [--rates 2,5,10]

The measured-force loop corrects c = -kappa C_model F_meas. Against a stiff contact the force grows
with the burr's push into the stock until the arm's true deflection C_true F takes the push up, so
the loop's gain along a direction is kappa times the generalized eigenvalue of C_model over C_true
there: above 1 it runs away (until the force limit stops the stream). The eigenvalues are computed
at the plan's first cutting pose with the true arm's secant compliance under 15 N (this script, like
the dry run's scoring, may read the simulated world's truth; ronaf does not).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def loop_gains(world, cal, plan, X_WI_true) -> np.ndarray:
    """Generalized eigenvalues of the paper's diagonal model over the true compliance (ascending)."""
    from scipy.linalg import eigh

    from ronaf.compensation.sim.world import make_cell
    from ronaf.models.stiffness import ToolDiagonal

    cell = make_cell(world, X_WI_true)
    k = int(np.flatnonzero(plan.p_I[:, 2] < 2.25e-3)[0])
    X_WS, X_WT, J = (cell.arm or cell.robot).fk_sensor_jacobian(plan.q[k])
    F = 15.0 * np.array([0.6, 0.0, 0.8])  # a typical cutting force: feed and axial
    C_true = cell.compliance.compliance_under(X_WT, J, X_WT[:3, :3] @ F)
    C_model = ToolDiagonal(tuple(cal.k_paper)).compliance_from_fk(X_WT, J)
    return eigh(C_model, C_true, eigvals_only=True)


def _one(name, plan, world, X_WI_true, config, material, radius):
    """A variant's run in a worker process (the compiled lockstep)."""
    from ronaf.compensation.dryrun.lockstep import run_variant

    return run_variant(name, plan, world, X_WI_true, config, None, material, radius)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--gains", default="0.25,0.5,0.75,1.0")
    ap.add_argument("--rates", default="2,5,10", help="max_correction_rate values, mm/s")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    args = ap.parse_args()
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from ronaf.compensation.dryrun.seed import DryRunOptions, log_to, prepare, score_variant
    from ronaf.compensation.service.config import read_config
    from ronaf.compensation.sim.world import world_params
    from ronaf.models.jit import cached

    cfg = read_config(ROOT / "examples" / "dry-run.toml")
    opts = DryRunOptions(shape=str(ROOT / "examples" / "small_bed.stl"), variants=("paper-tip",), jobs=1)
    seeds = [int(s) for s in args.seeds.split(",")]
    gains = [float(g) for g in args.gains.split(",")]
    rates = [float(r) for r in args.rates.split(",")]
    cached(("ronaf.compensation.dryrun.lockstep", "ronaf.compensation.precomp.job"), log_to(""))
    print(f"{'seed':>4} {'gain':>5} {'rate':>5} {'kappa*lmax':>10} {'outcome':>22} {'max_mm':>7} {'rms_mm':>7} "
          f"{'overcut_mm':>10} {'max_F_N':>7}")
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(max_workers=args.jobs) as ex:
        for seed in seeds:
            world = world_params(dict(cfg.get("sim", {})) | {"seed": seed})
            prep = prepare(opts, cfg, world, Path(tmp) / f"seed-{seed}", log=lambda line: None)
            plan_name, base = prep.configs["paper-tip"]
            plan = prep.plans[plan_name]
            lam = loop_gains(world, prep.calibration, plan, prep.X_WI_true)
            jobs = {}
            for g in gains:
                for r in rates:
                    c = replace(base, measured_gain=g, limits=replace(base.limits, max_correction_rate=r * 1e-3))
                    jobs[(g, r)] = ex.submit(_one, "paper-tip", plan, world, prep.X_WI_true, c, prep.material,
                                             prep.tool_radius)
            for (g, r), f in jobs.items():
                run = f.result()
                m = score_variant(run, prep, world)
                outcome = m["final_state"] + ("" if m["finished"] else f" ({run.reason})")
                print(f"{seed:4d} {g:5.2f} {r:5.1f} {g * lam.max():10.2f} {outcome:>22} {m['max_error_mm']:7.3f} "
                      f"{m['rms_error_mm']:7.3f} {m['max_overcut_mm']:10.3f} {m['max_force_n']:7.1f}", flush=True)
            print(f"seed {seed}: generalized eigenvalues of C_paper over C_true {np.round(lam, 2).tolist()}", flush=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
