"""The corrector in closed loop with the simulated cell, without zenoh (same messages as the wire)."""

from dataclasses import replace

import numpy as np
import pytest

from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.safety import Reason, SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.inputs import Latest, Sequencer
from ronaf.compensation.service.wire import Command, State, Wrench
from ronaf.compensation.sim import world as sim_world
from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.simnode import cell_messages
from ronaf.models.poses import invert_pose, make_pose


@pytest.fixture(scope="module")
def plan_dir(disc_plan_dir):
    return disc_plan_dir


EXACT_KINEMATICS = {"joint_offset_deg": 0.0, "link_length_mm": 0.0, "twist_deg": 0.0, "tool_offset_mm": 0.0}


def make_cell(plan, force_scale=1.3, compliance_scale=1.15, drift=None, seed=0, world="ideal", **sim):
    """The simulated cell cutting bone at the plan's placement. The safety tests run on the ideal
    world (a truth of the shape of ronaf's models: what they check is the stream's logic); the
    accuracy tests pass world="realistic" (a compliance and a cutting law of their own)."""
    w = sim_world.world_params({"world": world, "seed": seed, "force_scale": force_scale,
                                "compliance_scale": compliance_scale, "drift_mm": 0.0} | sim)
    cell = sim_world.make_cell(w, plan.X_WI, plan.dt)  # the patient DRB near the implant, moving with it
    cell.drift = drift
    sim_world.attach_true_force(cell, plan, plan.X_WI, w, plan.material, plan.tool_radius)  # cuts simulated bone
    cell.reset(plan.q[0])
    return cell


def run(plan, cell, corr, seconds, drop_ft_after=None, fake_ft=None, commands=None, drop_robot_after=None,
        before_step=None, after_step=None, robot_flags=None):
    """Closed loop; returns per-cycle records (t, state, sent, p_actual_I, p_plan_I, tau).
    ``before_step(k)`` and ``after_step(k, out)`` are called around each corrector step;
    ``robot_flags(t)``: the fault flags the robot's state carries at t."""
    latest, seq = Latest(), Sequencer()
    X_IW = invert_pose(plan.X_WI)
    rec, events = [], []
    out = corr.step(0.0)  # idle: hold the first setpoint
    for k in range(int(seconds / plan.dt)):
        step = cell.step(out.q)
        for topic, msg in cell_messages(step, seq):
            if isinstance(msg, Wrench) and drop_ft_after is not None and step.t > drop_ft_after:
                continue
            if topic == "robot/state" and drop_robot_after is not None and step.t > drop_robot_after:
                continue
            latest.take(msg)
        if robot_flags is not None and latest.robot is not None:
            latest.robot = replace(latest.robot, flags=robot_flags(step.t))
        if fake_ft is not None and step.t > fake_ft[0]:
            latest.ft = Wrench(10**6 + k, step.t, 10**6 + k, False, np.array(fake_ft[1]))
        cmd = Command.START if k == 0 else (commands or {}).get(k)
        if before_step is not None:
            before_step(k)
        out = corr.step(step.t, latest.ft, latest.tracker, latest.robot, cmd)
        if after_step is not None:
            after_step(k, out)
        events += [(step.t,) + e for e in out.events]
        p_act = (X_IW @ np.append(step.X_WT_actual[:3, 3], 1))[:3]
        kk, w = corr.plan.row_at(corr.state.tau)
        p_plan = (1 - w) * plan.p_I[kk] + w * plan.p_I[kk + 1]
        rec.append((step.t, out.state, out.sent, p_act, p_plan, corr.state.tau))
    return rec, events


def errors(rec, plan):
    """Distance (m) of the actual burr centre from the planned path (its setpoints, micrometres apart):
    the geometric error that shapes the bed; a lag along the path only shifts timing."""
    from scipy.spatial import cKDTree

    act = np.array([r[3] for r in rec])
    return cKDTree(plan.p_I).query(act)[0]


@pytest.mark.parametrize("mode", ["scale", "measured"])
def test_online_force_correction_beats_precompensation_alone(plan_dir, mode):
    """Both online force corrections in closed loop on a world of its own: the realistic world's
    compliance (joints of their own stiffness with backlash, a coupled tilted tool) and cutting law
    (another axial ratio and feed exponent, a radial force, cortical over cancellous bone), with
    exact kinematics (no tracker here). The plan is pre-compensated with the nominal joint model."""
    plan = StreamPlan.from_dir(plan_dir)
    secs = 12.0  # air moves, the first plunge and 9 s of cutting at up to ~15 N
    res = {}
    for use_force in (False, True):
        cell = make_cell(plan, world="realistic", force_scale=1.15, compliance_scale=1.1, **EXACT_KINEMATICS)
        corr = Corrector(plan, cell.robot, CorrectorConfig(use_force=use_force, force_correction=mode,
                                                           limits=SafetyLimits(dt=plan.dt)))
        rec, ev = run(plan, cell, corr, secs)
        assert all(r[2] for r in rec)  # a setpoint every cycle
        assert {e[1] for e in rec} <= {State.RUNNING}  # neither runs into the force limit
        res[use_force] = errors(rec, plan)
    # pre-compensation alone misses by the part of C F it did not predict (a force 1.15x, in other
    # directions, on an arm of another compliance): 0.06 mm at the 95th percentile. The online
    # correction removes part of it at the 95th percentile and at the worst: "scale" 0.78x,
    # "measured" 0.65x of precomp alone at p95 (0.78-0.94x and 0.65-0.78x over seeds 0-2)
    p95 = {k: np.percentile(v, 95) for k, v in res.items()}
    assert p95[True] < 0.9 * p95[False], p95
    assert res[True].max() < 0.95 * res[False].max(), (res[True].max(), res[False].max())
    assert p95[True] < 0.08e-3, p95


def test_stalled_ft_holds_then_feed_holds(plan_dir):
    plan = StreamPlan.from_dir(plan_dir)
    lim = SafetyLimits(dt=plan.dt)
    cell = make_cell(plan)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=lim))
    t_drop = 3.0
    rec, ev = run(plan, cell, corr, 5.0, drop_ft_after=t_drop)
    t_hold = next(e[0] for e in ev if e[1] == State.HOLD)
    t_fh = next(e[0] for e in ev if e[1] == State.FEED_HOLD)
    # the last sample taken before the drop is up to one period older than t_drop
    assert t_drop < t_hold <= t_drop + (lim.ft_hold_cycles + 2) * lim.dt
    assert t_drop + (lim.ft_stop_cycles - 1) * lim.dt < t_fh <= t_drop + (lim.ft_stop_cycles + 2) * lim.dt
    paused = [r for r in rec if r[1] == State.PAUSED]
    assert paused and paused[-1][5] == paused[0][5]  # stopped on the path: plan time frozen
    assert any(e[2] == Reason.FT_STALE_FEED_HOLD for e in ev)


def test_force_limit_feed_hold_then_retract(plan_dir):
    plan = StreamPlan.from_dir(plan_dir)
    lim = SafetyLimits(dt=plan.dt, force_limit=35.0)
    cell = make_cell(plan)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=lim))
    rec, ev = run(plan, cell, corr, 6.0, fake_ft=(2.0, [0.0, 40.0, 0.0, 0.0, 0.0, 0.0]))
    states = [e[1] for e in ev]
    assert states.index(State.FEED_HOLD) < states.index(State.RETRACT) < states.index(State.STOPPED)
    i_r = next(i for i, r in enumerate(rec) if r[1] == State.RETRACT)
    i_s = next(i for i, r in enumerate(rec) if r[1] == State.STOPPED)
    rise = rec[i_s][3] - rec[i_r][3]
    assert rise[2] > 0.8 * lim.retract_distance and np.linalg.norm(rise[:2]) < 0.3e-3  # straight up the tool axis


def test_drb_moved_pauses(plan_dir):
    plan = StreamPlan.from_dir(plan_dir)
    def shift(t):
        return make_pose(np.eye(3), np.array([0.0, 0.0015 * min(max(t - 2.0, 0) / 0.5, 1.0), 0.0]))
    cell = make_cell(plan, drift=shift)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=SafetyLimits(dt=plan.dt)))
    rec, ev = run(plan, cell, corr, 4.0)
    assert any(e[1] == State.PAUSED and e[2] == Reason.DRB_MOVED for e in ev)
    t_p = next(e[0] for e in ev if e[2] == Reason.DRB_MOVED)
    # the 1 mm threshold is crossed a third of the way into the 0.5 s shift (t = 2.33 s); the DRB pose
    # is averaged over 0.25 s first (the filter lags a ramp by its time constant), plus tracker latency
    assert 2.33 < t_p < 2.33 + 0.25 + 0.2


def test_envelope_clamps_a_wrong_correction_and_keeps_cutting(plan_dir):
    """A false tool calibration makes the tracker loop drag the burr 0.8 mm sideways against a
    0.3 mm margin: the correction is clamped so the expected burr stays within the margin, the
    clamp is counted and said on the status, and the stream goes on (the plan itself is fine)."""
    plan = StreamPlan.from_dir(plan_dir)
    X_MT = make_pose(np.eye(3), np.array([0.0008, 0.0, 0.0])) @ invert_pose(SimCell().X_TM)
    cell = make_cell(plan)
    X_DI = invert_pose(cell.X_WD0) @ plan.X_WI
    lim = SafetyLimits(dt=plan.dt, envelope_margin=0.3e-3, max_correction=2e-3)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=lim, X_MT=X_MT, X_DI=X_DI, tracker_gain=3.0))
    rec, ev = run(plan, cell, corr, 6.0)
    assert all(r[2] for r in rec) and rec[-1][1] == State.RUNNING
    assert not any(e[2] == Reason.ENVELOPE for e in ev)
    assert any(e[2] == Reason.ENVELOPE_CLAMP and "clamped" in e[3] for e in ev)
    assert corr.state.rejected.get("envelope_clamp", 0) > 0
    # the true burr is where the expected one is (within the margin) up to the deflection estimate's
    # error: the cell's compliance is 15 % off the model's, of a deflection under 1.2 mm (< 20 N here)
    err = errors(rec, plan)
    assert err.max() < lim.envelope_margin + 0.15 * 1.2e-3 + 0.02e-3  # without the clamp: 0.8 mm
    assert err.max() > 0.5 * lim.envelope_margin  # the clamp is what held it, not a correction that never came


def test_envelope_stops_when_the_plans_own_setpoint_is_outside(plan_dir):
    """A plan whose commands leave its own path (a corrupted pre-compensation: 2 mm sideways from
    t = 2 s, margin 0.5 mm) is refused where it leaves and the stream stops; nothing after is sent."""
    from dataclasses import replace

    plan = StreamPlan.from_dir(plan_dir)
    p_cmd = plan.p_cmd_I.copy()
    p_cmd[plan.t >= 2.0, 1] += 2.0e-3
    bad = replace(plan, p_cmd_I=p_cmd)
    cell = make_cell(plan)
    lim = SafetyLimits(dt=plan.dt)
    corr = Corrector(bad, cell.robot, CorrectorConfig(limits=lim, use_force=False))  # the plan's commands as they are
    rec, ev = run(bad, cell, corr, 4.0)
    refused = [i for i, r in enumerate(rec) if not r[2]]
    assert refused and rec[refused[0]][1] == State.STOPPED
    assert all(not r[2] or r[1] == State.STOPPED for r in rec[refused[0]:])
    assert any(e[2] == Reason.ENVELOPE and "plan's own setpoint" in e[3] for e in ev)
    assert 2.0 <= rec[refused[0]][5] < 2.0 + 0.1  # refused at the plan time where the command leaves the path
    assert errors(rec, plan).max() < lim.envelope_margin


def test_tracker_loop_follows_patient_drift(plan_dir):
    plan = StreamPlan.from_dir(plan_dir)
    def drift(t):
        return make_pose(np.eye(3), np.array([0.0004 * min(t / 2.0, 1.0), 0.0, 0.0]))
    res = {}
    for with_tracker in (False, True):
        cell = make_cell(plan, force_scale=1.0, compliance_scale=1.0, drift=drift)
        X_DI = invert_pose(cell.X_WD0) @ plan.X_WI
        cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell.X_TM) if with_tracker else None,
                              X_DI=X_DI if with_tracker else None)
        corr = Corrector(plan, cell.robot, cfg)
        rec, ev = run(plan, cell, corr, 5.0)
        # error against the plan carried along with the patient
        t = np.array([r[0] for r in rec])
        shift = np.array([drift(x)[:3, 3] for x in t])
        act = np.array([r[3] for r in rec]) - shift
        res[with_tracker] = np.linalg.norm(act[1:] - np.array([r[4] for r in rec])[:-1], axis=1)[t[1:] > 4.0]
    assert res[False].mean() > 0.3e-3
    assert res[True].mean() < 0.15e-3


def test_stale_robot_state_feed_holds(plan_dir):
    plan = StreamPlan.from_dir(plan_dir)
    lim = SafetyLimits(dt=plan.dt)
    cell = make_cell(plan)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=lim))
    rec, ev = run(plan, cell, corr, 4.0, drop_robot_after=2.0)
    t_fh = next(e[0] for e in ev if e[2] == Reason.ROBOT_STALE)
    assert 2.0 + (lim.robot_stale_cycles - 1) * lim.dt < t_fh <= 2.0 + (lim.robot_stale_cycles + 2) * lim.dt
    assert rec[-1][1] == State.PAUSED


def test_a_fault_the_robot_reports_pauses_and_no_resume_goes_while_it_lasts(plan_dir):
    """The robot's controller e-stopped from 1.0 to 1.6 s: feed hold at once, paused, naming it; a
    resume at 1.4 s is refused and said; the one at 2.0 s goes on from where the robot stands."""
    plan = StreamPlan.from_dir(plan_dir)
    lim = SafetyLimits(dt=plan.dt)
    cell = make_cell(plan)
    corr = Corrector(plan, cell.robot, CorrectorConfig(limits=lim))
    k = lambda t: int(round(t / plan.dt))  # noqa: E731
    rec, ev = run(plan, cell, corr, 3.0, robot_flags=lambda t: 1 if 1.0 <= t < 1.6 else 0,
                  commands={k(1.4): Command.RESUME, k(2.0): Command.RESUME})
    fh = next(e for e in ev if e[2] == Reason.ROBOT_FAULT)
    assert fh[1] == State.FEED_HOLD and 1.0 <= fh[0] <= 1.0 + 2 * plan.dt and "e-stopped" in fh[3]
    state_at = {round(r[0], 3): r[1] for r in rec}
    assert state_at[1.396] == State.PAUSED  # the feed hold's controlled stop is over within 0.4 s
    refused = [e for e in ev if 1.39 < e[0] < 1.42 and e[2] == Reason.ROBOT_FAULT]
    assert refused and refused[0][1] == State.PAUSED and "resume refused" in refused[0][3]
    assert state_at[1.8] == State.PAUSED  # cleared, but nothing moves without the operator
    resumed = next(e for e in ev if e[0] > 1.9 and e[2] == Reason.RESUME_REQUEST)
    assert resumed[1] == State.RUNNING and "from where the robot stands" in resumed[3]
    assert rec[-1][1] == State.RUNNING


def test_feed_override_holds_the_force_at_the_plans_limit(plan_dir):
    """The true force is 1.6x the prediction. Against a target of 0.8x the plan's peak prediction the
    tool would see up to 2x the target at full feed; the override slows the plan (the force falls with
    the feed as v^0.6) so the force stays near the target, and the run takes longer."""
    plan = StreamPlan.from_dir(plan_dir)
    target = 0.8 * float(np.linalg.norm(plan.F_I[plan.t < 10.0], axis=1).max())  # of what the 12 s run reaches
    out = {}
    for override in (False, True):
        cell = make_cell(plan, force_scale=1.6)
        forces = []
        step = cell.step
        cell.step = lambda q, step=step, forces=forces: (lambda r: (forces.append(np.linalg.norm(r.F_W)), r)[1])(step(q))
        corr = Corrector(plan, cell.robot, CorrectorConfig(use_force=False, feed_override=override, force_target=target,
                                                           limits=SafetyLimits(dt=plan.dt, force_limit=200.0)))
        run(plan, cell, corr, 12.0)
        out[override] = (np.array(forces), corr.state.tau)
    F_off, tau_off = out[False]
    F_on, tau_on = out[True]
    assert F_off.max() > 1.5 * target  # the situation is real
    # entries pass in peaks while the override (filter, ruckig ramp, and the force's own wind-up, which
    # is slower at a low feed: tau ~ c e F / v) catches up; while cutting the force sits at or just
    # below the target (the look-ahead aims at 0.85 of it), and well below the unregulated force
    late_on, late_off = F_on[int(6.0 / plan.dt):], F_off[int(6.0 / plan.dt):]
    assert 0.6 * target < np.median(late_on) < 1.05 * target, (np.median(late_on), target)
    # and at the 95th percentile at least half the unregulated excess over the target is gone
    p_on, p_off = np.percentile(late_on, 95), np.percentile(late_off, 95)
    assert p_on - target < 0.5 * (p_off - target), (p_on, p_off, target)
    assert tau_on < 0.8 * tau_off


def test_pause_unloads_the_precompensation(plan_dir):
    """A pause stops the feed, the force decays with it, and so must the plan's compensation: the
    burr must not spring into the wall by C F."""
    plan = StreamPlan.from_dir(plan_dir)
    cell = make_cell(plan, force_scale=1.0, compliance_scale=1.0)
    corr = Corrector(plan, cell.robot, CorrectorConfig(use_force=False, feed_override=False, limits=SafetyLimits(dt=plan.dt)))
    offsets = np.linalg.norm(plan.p_cmd_I - plan.p_I, axis=1)
    k_cut = int(np.argmax(offsets > 0.4e-3))  # a row where the plan leans 0.4 mm against the force
    t_pause = plan.t[k_cut] + 0.3
    rec, ev = run(plan, cell, corr, t_pause + 1.5, commands={int(t_pause / plan.dt): Command.PAUSE})
    assert any(e[1] == State.PAUSED for e in ev)
    i_p = next(i for i, r in enumerate(rec) if r[1] == State.PAUSED)
    k = min(int(rec[i_p][5] / plan.dt), plan.n - 1)
    assert offsets[k] > 0.2e-3  # the plan still leans against a force where it stopped
    # at rest: no force, and the burr where the plan is, not C F into the wall
    assert np.linalg.norm(cell.F_W) < 1.0
    err = errors(rec[-50:], plan)
    assert err.max() < 0.05e-3, err.max()


def test_nearest_rotation_equals_the_svd_projection():
    """The DRB pose average is projected back onto SO(3) by the polar Newton iteration: the same
    rotation as the SVD projection for blends of rotations up to 10 deg apart."""
    from scipy.spatial.transform import Rotation

    from ronaf.models.poses import nearest_rotation

    rng = np.random.default_rng(2)
    for _ in range(200):
        R1 = Rotation.from_rotvec(rng.normal(size=3) * 2.0).as_matrix()
        R2 = R1 @ Rotation.from_rotvec(rng.normal(size=3) * np.radians(10.0) / np.sqrt(3)).as_matrix()
        a = rng.uniform(0.0, 1.0)
        M = (1 - a) * R1 + a * R2
        U, _, Vt = np.linalg.svd(M)
        ref = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        np.testing.assert_allclose(nearest_rotation(M), ref, atol=1e-12)


WARM_UP_CHECK = r"""
import sys
import numpy as np
from ronaf.models import jit
from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.online.safety import SafetyLimits
from ronaf.compensation.sim.cell import SimCell
from ronaf.models.poses import invert_pose, make_pose
from tests.compensation.online.test_corrector import make_cell, run

plan = StreamPlan.from_dir(sys.argv[1])
cell = make_cell(plan)
cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell.X_TM), X_DI=invert_pose(cell.X_WD0) @ plan.X_WI)
corr = Corrector(plan, cell.robot, cfg)
corr.warm_up()
jit.warm_up()  # what SimNode does for the cell
dispatchers = {f"{m.__name__}.{k}": v for m in list(sys.modules.values()) if m.__name__.startswith("ronaf.")
               for k, v in vars(m).items() if hasattr(v, "signatures")}
before = {k: len(v.signatures) for k, v in dispatchers.items()}
rec, _ = run(plan, cell, corr, 1.5)
after = {k: len(v.signatures) for k, v in dispatchers.items()}
assert len(rec) > 300 and corr.state.tracker_on and corr.state.drb is not None, (len(rec), corr.state)
print({k: (before[k], after[k]) for k in before if after[k] != before[k]})
"""


@pytest.mark.slow
def test_warm_up_leaves_nothing_to_compile_in_the_run(plan_dir):
    """In a fresh process (no kernel loaded yet): after Corrector.warm_up and the cell's warm-up, a
    closed-loop run with the tracker correction on adds no kernel signature, i.e. no cycle waits
    for a compile (seconds) or a cache load (~10 ms), either far beyond a 4 ms cycle."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    out = subprocess.run([sys.executable, "-c", WARM_UP_CHECK, str(plan_dir)], cwd=root, capture_output=True, text=True,
                         env={**__import__("os").environ, "PYTHONPATH": str(root)}, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "{}", f"kernels compiled during the run: {out.stdout}"


def test_the_lead_along_the_feed_follows_the_smaller_ratio(plan_dir):
    """The "scale" correction leads by s C F_pred. Along the planned feed it uses the smaller of the
    fast ratio and its slow average (the bone does not take back a lead it does not resist), across
    the feed the fast one. With the ratios pinned (fast 1.8, slow 1.2; no learning), the command's
    lead over the plan along the feed is 1.2/1.8 of the fast-only one, and across the feed the same.
    (The lateral correction from the measured force is off: this is the lead alone.)"""
    plan = StreamPlan.from_dir(plan_dir)
    R_IW = plan.X_WI[:3, :3].T
    u_I = np.zeros_like(plan.p_I)
    u_I[:-1] = np.diff(plan.p_I, axis=0)
    n = np.linalg.norm(u_I, axis=1)
    u_I[n > 1e-9] /= n[n > 1e-9, None]
    leads = {}
    for mode in ("fast", "min"):
        cell = make_cell(plan)
        corr = Corrector(plan, cell.robot, CorrectorConfig(along_feed_scale=mode, scale_min_force=1e6, feed_override=False,
                                                           lateral_gain=0.0, limits=SafetyLimits(dt=plan.dt)))
        rows = []

        def pin(k, corr=corr):
            corr.state.force_scale, corr.state.force_scale_slow = 1.8, 1.2

        def record(k, out, corr=corr, rows=rows):
            kk, w = corr.plan.row_at(corr.state.tau)
            if corr.state.rate > 0.999 and np.linalg.norm(plan.F_I[kk]) > 5.0 and w < 0.9:  # cutting at full feed
                p_plan_I = (1 - w) * plan.p_I[kk] + w * plan.p_I[kk + 1]
                lead_I = R_IW @ (out.p_cmd_W - plan.X_WI[:3, 3]) - p_plan_I
                along = float(lead_I @ u_I[kk])
                rows.append((kk, along, np.linalg.norm(lead_I - along * u_I[kk])))

        run(plan, cell, corr, 8.0, before_step=pin, after_step=record)
        leads[mode] = np.array(rows)
    fast, low = leads["fast"], leads["min"]
    assert len(fast) > 500 and len(low) > 500  # seconds of cutting at full feed
    # the nominal lead along the feed is tenths of a millimetre here (C F_pred at up to ~15 N)
    assert np.median(fast[:, 1]) > 0.1e-3, np.median(fast[:, 1])
    # the same rows in both runs (the two arms differ by micrometres): compare row by row
    common, ia, ib = np.intersect1d(fast[:, 0], low[:, 0], return_indices=True)
    assert len(common) > 300
    ratio = low[ib, 1] / fast[ia, 1]
    assert abs(np.median(ratio) - 1.2 / 1.8) < 0.03, np.median(ratio)
    across = low[ib, 2] - fast[ia, 2]
    assert np.percentile(np.abs(across), 95) < 5e-6, np.percentile(np.abs(across), 95)


def test_unloaded_margin_keeps_the_unloaded_burr_near_the_plan(plan_dir):
    """SafetyLimits.unloaded_margin: wherever the command would leave the burr if the force vanished
    (the lead of the pre-compensation and the online correction), it stays within the margin of a
    planned centre, so a breakout springs it no farther than that beyond the planned bed. Without it
    the lead puts the unloaded burr tenths of a millimetre off (down into the floor, into the wall)."""
    from scipy.spatial import cKDTree

    plan = StreamPlan.from_dir(plan_dir)
    tree, X_IW = cKDTree(plan.p_I), invert_pose(plan.X_WI)
    off = {}
    for margin in (None, 0.05e-3):
        cell = make_cell(plan)
        corr = Corrector(plan, cell.robot, CorrectorConfig(limits=SafetyLimits(dt=plan.dt, unloaded_margin=margin)))
        d = []

        def unloaded(k, out, d=d):  # where the command leaves the burr when unloaded (no tracker loop here)
            d.append(tree.query((X_IW @ np.append(out.p_cmd_W, 1.0))[:3])[0])

        rec, _ = run(plan, cell, corr, 8.0, after_step=unloaded)
        assert all(r[2] for r in rec) and {r[1] for r in rec} <= {State.RUNNING}
        off[margin] = (np.array(d), corr.state.rejected.get("unloaded_guard", 0))
    assert off[None][0].max() > 0.15e-3, off[None][0].max()  # the lead, unguarded
    assert off[0.05e-3][0].max() <= 0.05e-3 + 1e-9, off[0.05e-3][0].max()
    assert off[0.05e-3][1] > 100 and off[None][1] == 0


def test_a_broken_plan_directory_is_refused_naming_the_file(plan_dir, tmp_path):
    import shutil

    from ronaf.models.errors import RonafValueError

    ok = StreamPlan.from_dir(plan_dir)
    lines = (plan_dir / "plan.csv").read_text().splitlines()
    header, first = lines[0], lines[1].split(",")
    cases = {
        "not a number": [header, ",".join(["abc"] + first[1:])] + lines[2:],
        "fields missing": [header, ",".join(first[:5])] + lines[2:],
        "no setpoints": [header],
        "NaN": [header, ",".join([first[0], "nan"] + first[2:])] + lines[2:],
    }
    for why, text in cases.items():
        d = tmp_path / why.replace(" ", "_")
        shutil.copytree(plan_dir, d)
        (d / "plan.csv").write_text("\n".join(text) + "\n")
        if why == "no setpoints":
            (d / "joints.csv").write_text((plan_dir / "joints.csv").read_text().splitlines()[0] + "\n")
        with pytest.raises(RonafValueError, match="plan.csv") as e:
            StreamPlan.from_dir(d)
        assert why != "no setpoints" or "at least two" in str(e.value)
    # a blank line is no setpoint: the plan reads as its CSV files without it
    ref = tmp_path / "csv_only"
    shutil.copytree(plan_dir, ref)
    (ref / "plan.npz").unlink()
    from_csv = StreamPlan.from_dir(ref)
    np.testing.assert_allclose(from_csv.p_I, ok.p_I, rtol=0, atol=1e-9)  # the CSV's printed digits (m)
    d = tmp_path / "blank"
    shutil.copytree(plan_dir, d)
    (d / "plan.csv").write_text("\n".join(lines[:2] + [""] + lines[2:]) + "\n")
    np.testing.assert_array_equal(StreamPlan.from_dir(d).p_I, from_csv.p_I)


def test_the_force_ahead_is_the_largest_over_the_look_ahead():
    """F_ahead[k] = max |F| over rows k .. k + n - 1 (fewer at the plan's end), for window lengths
    of one row to longer than the plan."""
    from ronaf.compensation.online.corrector import window_max

    x = np.random.default_rng(3).uniform(0.0, 30.0, 300)
    for n in (1, 2, 5, 64, 75, 299, 300, 301, 1000):
        want = np.array([x[k:k + n].max() for k in range(len(x))])
        np.testing.assert_array_equal(window_max(x, n), want)


def test_a_spindle_marker_with_the_unseen_shank_added_steers_the_ball(plan_dir):
    """A tool marker on the spindle does not see the shank bend (15 um/N here): the tracker loop
    steers the spindle and the ball stays behind by the shank's bending. With the bench's compliance
    added to where the marker puts the burr, the loop sees the ball as a marker on the burr would
    (the same correction) and that error goes (the burr against the planned point of the same plan
    time: the bending lags along the feed)."""
    plan = StreamPlan.from_dir(plan_dir)
    c = 15e-6
    out = {}
    for mount, unseen in (("spindle", 0.0), ("spindle", 15.0), ("burr", 0.0)):
        cell = make_cell(plan, force_scale=1.0, compliance_scale=1.0, marker_mount=mount, shank_compliance_um_per_n=15.0)
        X_DI = invert_pose(cell.X_WD0) @ plan.X_WI
        cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell.X_TM), X_DI=X_DI,
                              unseen_tool_um_per_n=unseen, tracker_gain=2.0)
        corr = Corrector(plan, cell.robot, cfg)
        F_lat = []

        def after_step(k, o, cell=cell, F_lat=F_lat):
            F, a = cell.F_W, cell.records().cell[0]["X_nom"][:3, 2]
            F_lat.append(np.linalg.norm(F - (F @ a) * a))

        rec, _ = run(plan, cell, corr, 6.0, after_step=after_step)
        t = np.array([r[0] for r in rec])
        late = t[1:] > 4.0
        act, planned = np.array([r[3] for r in rec]), np.array([r[4] for r in rec])
        e = np.linalg.norm(act[1:] - planned[:-1], axis=1)[late].mean()
        out[(mount, unseen)] = (e, np.mean(np.array(F_lat)[1:][late]), corr.state.corr_tracker.copy())
    (e_blind, f_lat, _), (e_seen, _, corr_seen) = out[("spindle", 0.0)], out[("spindle", 15.0)]
    assert f_lat > 3.0  # the shank bends by c |F_lat|: 45 um and more
    assert e_blind - e_seen > 0.5 * c * f_lat, out
    np.testing.assert_allclose(corr_seen, out[("burr", 0.0)][2], atol=5e-6)  # as a marker on the burr sees it
