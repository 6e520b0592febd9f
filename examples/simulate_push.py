"""Simulate the paper's stiffness experiment on the simulated RX90 (the dry run's realistic world,
seed 7) and write the push data: `python examples/simulate_push.py [OUT.csv]`, then
`ronaf calibrate stiffness OUT.csv --out k.json` and `ronaf plan --stiffness k.json --compensation joint`.
It also writes `tool_bench.csv` beside OUT.csv: the tool of examples/world_dynamics.toml's world (a
marker on the spindle, a shank that bends) on a bench, for `--tool-bench tool_bench.csv`.

The displacements are measured as on a real cell: the tracker sees the tool marker, the tool is
calibrated by pivoting in a divot and the tracker registered to the robot from tool-tip points first."""

import sys
from pathlib import Path

import numpy as np

from ronaf.compensation.sim.experiments import (
    PUSH_DIRECTIONS,
    calibrate_tool,
    push_poses,
    simulate_push_experiment,
    simulate_robot_tracker,
    simulate_tool_bench,
    simulate_tool_pivot,
)
from ronaf.compensation.sim.simworld import REALISTIC_DYNAMICS
from ronaf.compensation.sim.world import make_cell, true_X_WI, world_params
from ronaf.models.io import atomic_write_text
from ronaf.models.robot import Robot
from ronaf.planner.plan import plan_csv

SEED = 7


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("push_experiment.csv")
    robot = Robot()
    cell = make_cell(world_params({"world": "realistic", "seed": SEED, "drift_mm": 0.0}), true_X_WI(robot), robot=robot)
    X_MT, _ = calibrate_tool(*simulate_tool_pivot(cell))
    X_WO = simulate_robot_tracker(cell, X_MT)[0].X_AB
    # five poses that move joints 4-6 enough for the joint model to be identifiable, nine directions
    poses = push_poses(robot.nominal_q)
    data = simulate_push_experiment(cell, poses, 25.0 * PUSH_DIRECTIONS, X_MT, X_WO)
    cols = {n: data.F[:, i] for i, n in enumerate(("fx", "fy", "fz"))}
    cols |= {n: data.d[:, i] for i, n in enumerate(("dx", "dy", "dz"))}
    cols |= {f"q{i + 1}": data.q[:, i] for i in range(6)}
    atomic_write_text(out, plan_csv(cols, {k: ".9g" for k in cols}))
    print(f"wrote {out}: {len(data.F)} pushes of 25 N at {len(poses)} poses (tool frame, N and m)")
    dynamic = make_cell(world_params(REALISTIC_DYNAMICS | {"seed": SEED, "drift_mm": 0.0}), true_X_WI(robot), robot=robot)
    loads, d = simulate_tool_bench(dynamic, np.random.default_rng(SEED))
    bench = out.with_name("tool_bench.csv")
    atomic_write_text(bench, plan_csv({"load_n": loads, "displacement_mm": d * 1e3}, {"load_n": ".3g", "displacement_mm": ".4f"}))
    print(f"wrote {bench}: {len(loads)} loads on the ball across the shank (N, mm)")


if __name__ == "__main__":
    main()
