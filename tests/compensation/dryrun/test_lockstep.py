"""The dry run's compiled lockstep is the service's path: the same corrector step, the same cell, the
same inputs as the streamer's ``Latest`` holds them; and a seed's results do not depend on how many
processes ran it."""

import json

import numpy as np
import pytest

from ronaf.compensation.cli.main import main
from ronaf.compensation.dryrun.lockstep import run_variant
from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.safety import SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.inputs import Latest, Sequencer
from ronaf.compensation.service.wire import Command, decode, encode
from ronaf.compensation.sim import world as sim_world
from ronaf.compensation.sim.simnode import cell_messages
from ronaf.models.poses import invert_pose


def test_the_compiled_lockstep_is_the_services_path(disc_plan_dir):
    """A variant with every online correction on (force, tracker loop, feed override) on the realistic
    world, run twice: by the compiled lockstep, and in Python as ``ronaf serve`` runs it, each cycle's
    sensor messages through the wire's encoding and the streamer's ``Latest`` into ``Corrector.step``,
    its setpoint back to the cell. The same run: the burr where it was, to rounding, every cycle."""
    plan = StreamPlan.from_dir(disc_plan_dir)
    world = sim_world.world_params({"seed": 2})
    X_WI = plan.X_WI
    cell0, _ = sim_world.variant_cell(plan, world, X_WI, plan.material, plan.tool_radius)
    cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell0.X_TM), X_DI=invert_pose(cell0.X_WD0) @ X_WI)
    compiled = run_variant("full", plan, world, X_WI, cfg)
    n = 2500  # 10 s: the first plunge and cutting, the tracker loop on
    cell, _ = sim_world.variant_cell(plan, world, X_WI, plan.material, plan.tool_radius)
    corr = Corrector(plan, cell.robot, cfg)
    latest, seq = Latest(), Sequencer()
    q, p_W, tau = plan.q[0].copy(), [], []
    for k in range(n):
        step = cell.step(q)
        for _, msg in cell_messages(step, seq):
            latest.take(decode(encode(msg)))  # on the wire and back, as the streamer receives it
        out = corr.step(step.t, latest.ft, latest.tracker, latest.robot, Command.START if k == 1 else None)
        if out.sent:
            q = out.q
        p_W.append(step.X_WT_actual[:3, 3].copy())
        tau.append(corr.state.tau)
    assert corr.state.tracker_on and corr.state.force_scale != 1.0  # the online corrections were at work
    got = compiled.actual_I[:n]
    X_IW = invert_pose(X_WI)
    D = cell0.drift.many(compiled.t[:n]) @ (cell0.X_WD0 @ invert_pose(cell0.X_WD0))
    ref = np.einsum("nji,nj->ni", D[:, :3, :3], np.array(p_W) - D[:, :3, 3]) @ X_IW[:3, :3].T + X_IW[:3, 3]
    assert np.abs(got - ref).max() < 1e-9  # m: the same trajectory (rounding differences stay that small)
    x = compiled.planned_I[:n]
    k = np.minimum((np.array(tau) / plan.dt).astype(int), plan.n - 2)
    assert np.abs(x[:, 2] - plan.p_I[k, 2]).max() < 0.1e-3  # and the same plan time (within a row's step)


@pytest.mark.slow
def test_a_seed_gives_the_same_metrics_in_one_process_or_two(tmp_path):
    """The dry run of a seed in this process (--jobs 1) and over two workers: the same metrics.json
    but for the wall time."""
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(0.6e-3, 2.5e-3, 2.5e-3, 64).translate((0, 0, -0.6e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "tiny.stl")
    got = []
    for jobs in ("1", "2"):
        out = tmp_path / f"jobs{jobs}"
        assert main(["dry-run", str(tmp_path / "tiny.stl"), "--variants", "none,precomp,full", "--seed", "7", "--jobs", jobs,
                     "--out", str(out)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        m.pop("wall_time_s")
        got.append(m)
    assert got[0] == got[1]
    assert got[0]["variants"]["full"]["finished"]
