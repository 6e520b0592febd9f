"""The service over real zenoh sessions on loopback with explicit endpoints."""

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ronaf.compensation.online.safety import Reason, SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.heartbeat import Heartbeat
from ronaf.compensation.service.plans import pack_plan, unpack_plan
from ronaf.compensation.service.streamer import Streamer
from ronaf.compensation.service.wire import Command, Control, State, Wrench, decode, encode, key
from ronaf.compensation.sim.cell import PathForce, SimCell
from ronaf.compensation.sim.simnode import SimNode
from ronaf.models.poses import invert_pose, make_pose
from tests.compensation.service.conftest import BUSY_SIM, busy_config, end_processes, free_port, wait_for, wait_for_line

ROOT = Path(__file__).resolve().parents[3]


class Cell:
    """Streamer + SimNode on two peer sessions over loopback, ticking in threads."""

    def __init__(self, plan_dir, config=None, drift=None, ft_enabled=None, clock="timer", tracker_enabled=None):
        port = free_port()
        self.a = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"]))
        self.b = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
        self.plan = StreamPlan.from_dir(plan_dir)
        sim = SimCell(dt=self.plan.dt, drift=drift)
        sim.X_WD0 = self.plan.X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))
        sim.force = PathForce(self.plan.X_WI, self.plan.p_I, self.plan.F_I, self.plan.dt)
        sim.reset(self.plan.q[0])
        self.sim = sim
        # the robot's watchdog at 100 ms, not 3 cycles: threads on a busy machine miss a few cycles
        # (the watchdog itself: tests/compensation/sim/test_guard.py, and the processes' test)
        self.node = SimNode(self.b, sim, ft_enabled=ft_enabled, hold_cycles=25, tracker_enabled=tracker_enabled)
        self.streamer = Streamer(self.a, config=config or CorrectorConfig(limits=SafetyLimits(dt=self.plan.dt)), clock=clock)
        self.streamer.load(self.plan)
        self.setpoints, self.status = [], []
        self._subs = [self.b.declare_subscriber(key("ronaf", "robot", "setpoint"),
                                                lambda s: self.setpoints.append(decode(s.payload.to_bytes()))),
                      self.b.declare_subscriber(key("ronaf", "status"),
                                                lambda s: self.status.append(decode(s.payload.to_bytes())))]
        self.stop = threading.Event()
        self.heartbeat = None
        time.sleep(0.5)  # let the sessions connect
        self.threads = [threading.Thread(target=self.node.run, args=(self.stop,)),
                        threading.Thread(target=self.streamer.run, args=(self.stop,))]
        for t in self.threads:
            t.start()

    def start(self):
        """Start as ``ronaf stream`` does: the operator's heartbeat, then the start control."""
        self.heartbeat = Heartbeat(self.b)
        time.sleep(0.2)
        self.b.put(key("ronaf", "control"), encode(Control(1, 0.0, Command.START)))

    def run_until(self, pred, timeout=60.0, linger=0.0):
        """Start the plan, wait until ``pred()`` (at most ``timeout`` s of wall time: generous, a
        busy machine runs the threads slowly), let it run ``linger`` s more, then close the cell."""
        try:
            self.start()
            assert self.wait_for(pred, timeout), [s.text for s in self.status]
            time.sleep(linger)
        finally:
            self.close()

    def wait_for(self, pred, timeout):
        return wait_for(pred, timeout)

    STALE = {int(Reason.FT_STALE_FEED_HOLD), int(Reason.ROBOT_STALE), int(Reason.OPERATOR_LOST), int(Reason.TRACKER_SILENT)}

    def resuming_stale(self, pred, reasons=None, before=np.inf):
        """``pred``, resuming a run that a starved machine paused (a stale input, as it must; one of
        ``reasons``, by default every stale input's; paused before ``before`` s on the sensors'
        clock), as the operator would; each such pause resumed once."""
        resumed = set()
        reasons = self.STALE if reasons is None else {int(r) for r in reasons}

        def check() -> bool:
            changes = [s for s in self.status if s.reason != Reason.NONE]  # not a remark between cycles (a link's gap)
            last = changes[-1] if changes else None
            if last is not None and last.state == State.PAUSED and last.reason in reasons and last.seq not in resumed \
                    and last.t_source < before:
                resumed.add(last.seq)
                self.b.put(key("ronaf", "control"), encode(Control(100 + len(resumed), 0.0, Command.RESUME)))
            return pred()

        return check

    def close(self):
        if self.heartbeat is not None:
            self.heartbeat.stop()
        self.stop.set()
        for t in self.threads:
            t.join()
        for s in self._subs:
            s.undeclare()
        self.streamer.close()
        self.node.close()
        self.a.close()
        self.b.close()


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.parametrize("clock", ["timer", "ft"])
def test_setpoints_every_cycle_without_gaps(plans, clock):
    """Threads on two sessions, as ``ronaf serve`` and ``ronaf sim`` run: nothing is lost between
    streamer and robot and the plan runs to its end, however the machine schedules the threads
    (how many cycles a busy machine misses is measured in benchmarks/bench_realtime.py)."""
    # the synthetic force follows the burr's speed, which a starved thread makes jerky: not bone, so
    # the breakthrough detector (which would read a stalled burr's falling force as soft tissue) is off
    from ronaf.compensation.online.breakthrough import BreakthroughConfig

    c = Cell(plans / "short", clock=clock, config=CorrectorConfig(limits=SafetyLimits(dt=0.004),
                                                                   breakthrough=BreakthroughConfig(enabled=False)))
    c.run_until(c.resuming_stale(lambda: any(s.state == State.FINISHED for s in c.status)), 120)
    run = [s for s in c.setpoints if s.state in (State.RUNNING, State.HOLD)]
    seq = np.array([s.seq for s in c.setpoints])
    assert np.all(np.diff(seq) == 1)  # nothing lost between streamer and robot
    idx = np.array([s.index for s in run])
    assert np.all(np.diff(idx) >= 0) and idx[-1] >= c.plan.n - 2
    assert all(np.all(np.isfinite(s.q)) for s in c.setpoints)


def lockstep_pair(plan, clock="timer", config=None, ft_latest_only=False):
    """Streamer and sim node polled on one session (no threads: the outcome does not depend on the
    machine's load); returns (session, node, streamer)."""
    s = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    sim = SimCell(dt=plan.dt)
    sim.X_WD0 = plan.X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))
    sim.force = PathForce(plan.X_WI, plan.p_I, plan.F_I, plan.dt)
    sim.reset(plan.q[0])
    node = SimNode(s, sim, ft_latest_only=ft_latest_only, polled=True)
    st = Streamer(s, config=config or CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), clock=clock, polled=True)
    st.load(plan)
    return s, node, st


def lockstep_cycles(node, st, n: int, sub=None, sink=None, tick: bool = True) -> list:
    """n periods of the polled pair: the cell steps, the streamer takes its samples (and with
    ``tick`` runs a cycle on the sensors' clock), the cell takes the setpoint; what arrives on
    ``sub`` is decoded into ``sink``. Returns what each tick returned."""
    out = []
    for _ in range(n):
        t = node.tick().t
        st.poll()
        if tick:
            out.append(st.tick(now=t))
        node.poll()
        while sub is not None and (smp := sub.try_recv()) is not None:
            sink.append(decode(smp.payload.to_bytes()))
    return out


def test_the_ft_clock_runs_one_cycle_on_each_periods_first_sample(plans):
    """--clock ft: a cycle starts in the F/T subscriber on the first sample of each period (the
    sensor samples at 1 kHz, four per 4 ms period), so every setpoint carries a sample's time, one
    per period, and none is lost (the subscriber path, polled: independent of scheduling)."""
    plan = StreamPlan.from_dir(plans / "short")
    s, node, st = lockstep_pair(plan, clock="ft")
    got, ft_times = [], []
    sub = s.declare_subscriber(key("ronaf", "robot", "setpoint"), zenoh.handlers.FifoChannel(4096))
    try:
        st.command(Command.START)
        for _ in range(600):
            step = node.tick()
            ft_times += [w.t for w in step.ft]
            st.poll()  # the F/T samples arrive: the first of the period runs the cycle
            node.poll()
            while (smp := sub.try_recv()) is not None:
                got.append(decode(smp.payload.to_bytes()))
    finally:
        sub.undeclare()
        st.close()
        node.close()
        s.close()
    t_sp = np.array([sp.t_source for sp in got])
    assert len(got) >= 599 and np.all(np.diff([sp.seq for sp in got]) == 1)
    assert np.isin(t_sp, np.array(ft_times)).all()  # each cycle ran on a sample as it arrived
    np.testing.assert_allclose(np.diff(t_sp), plan.dt, atol=1e-9)  # one per period
    assert any(sp.state == State.RUNNING for sp in got)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.parametrize("clock", ["timer", "ft"])
def test_stalled_ft_hold_then_feed_hold(plans, clock):
    """Threads: a silent F/T sensor holds the last correction, then feed-holds, in that order and
    never early on the sensors' clock. With the F/T clock the cycles stop with the samples and the
    watchdog tick takes over. (The exact cycle counts: the lockstep test below.)"""
    t_stop = 1.5
    lim = SafetyLimits(dt=0.004)
    c = Cell(plans / "short", ft_enabled=lambda t: t < t_stop, clock=clock)
    # a starved machine may pause the run before t_stop (a stale input, as it must): resumed, as an operator would
    c.run_until(c.resuming_stale(lambda: any(s.state == State.PAUSED and s.t_source > t_stop for s in c.status),
                                 before=t_stop), 60)
    t_sim0 = next(s.t_source for s in c.status if s.state == State.RUNNING)  # sensor time at start
    early = lim.dt + 1e-3  # the last sample is at most one sensor period before t_stop; the clock estimate ~1 ms
    after = t_stop + lim.dt - early
    hold = next(s for s in c.status if s.state == State.HOLD and s.t_source > after)
    fh = next(s for s in c.status if s.state == State.FEED_HOLD and s.t_source > after)
    assert fh.reason == Reason.FT_STALE_FEED_HOLD and hold.t_source < fh.t_source
    assert t_stop + lim.ft_hold_cycles * lim.dt - early < hold.t_source
    assert t_stop + lim.ft_stop_cycles * lim.dt - early < fh.t_source
    assert t_sim0 < t_stop


def test_stalled_ft_transitions_at_their_cycle_counts(plans):
    """Polled lockstep (the sensors' clock, no threads): with the F/T silent from t_stop, the stream
    holds after exactly ft_hold_cycles periods and feed-holds after ft_stop_cycles."""
    plan = StreamPlan.from_dir(plans / "short")
    lim = SafetyLimits(dt=plan.dt)
    s, node, st = lockstep_pair(plan, ft_latest_only=True)
    t_stop = 1.5
    node.ft_enabled = lambda t: t < t_stop
    status = []
    sub = s.declare_subscriber(key("ronaf", "status"), zenoh.handlers.FifoChannel(4096))
    try:
        st.command(Command.START)
        lockstep_cycles(node, st, int(2.0 / plan.dt), sub, status)
    finally:
        sub.undeclare()
        st.close()
        node.close()
        s.close()
    t_last = st.latest.ft.t_source  # the newest sample the streamer took
    hold = next(m for m in status if m.state == State.HOLD)
    fh = next(m for m in status if m.state == State.FEED_HOLD)
    assert fh.reason == Reason.FT_STALE_FEED_HOLD
    # the first cycle at which the newest sample is more than N whole periods old
    assert t_last < t_stop
    assert hold.t_source == pytest.approx(t_last + (lim.ft_hold_cycles + 1) * lim.dt, abs=1e-6)
    assert fh.t_source == pytest.approx(t_last + (lim.ft_stop_cycles + 1) * lim.dt, abs=1e-6)


def test_a_failing_cycle_ends_in_a_safe_state_and_the_node_takes_a_new_plan(plans, caplog):
    """An exception inside a cycle (injected into the compiled step) is not just counted: the stream feed-holds
    and stops with Reason.INTERNAL_ERROR and a status naming the exception, the traceback is
    logged, every cycle still sends a setpoint, and the streamer loads and runs a new plan."""
    plan = StreamPlan.from_dir(plans / "short")
    s, node, st = lockstep_pair(plan, ft_latest_only=True)
    status = []
    sub = s.declare_subscriber(key("ronaf", "status"), zenoh.handlers.FifoChannel(4096))

    def cycles(n):
        return lockstep_cycles(node, st, n, sub, status)

    try:
        st.command(Command.START)
        cycles(250)  # 1 s: running
        corr = st.corrector
        real, calls = corr._kernel, []

        def broken(*a, **k):
            calls.append(1)
            if len(calls) == 1:
                raise FloatingPointError("injected: IK blew up")
            return real(*a, **k)

        corr._kernel = broken
        with caplog.at_level("ERROR", logger="ronaf.service"):
            sent = cycles(250)
        assert all(sp is not None and np.all(np.isfinite(sp.q)) for sp in sent)  # no gap at the controller
        err = [m for m in status if m.reason == Reason.INTERNAL_ERROR]
        assert err and err[0].state == State.FEED_HOLD and "FloatingPointError" in err[0].text and "injected" in err[0].text
        assert status[-1].state == State.STOPPED and status[-1].reason == Reason.INTERNAL_ERROR
        assert sent[-1].state == State.STOPPED and np.array_equal(sent[-1].q, sent[-2].q)  # standing still
        assert "Traceback" in caplog.text and "FloatingPointError" in caplog.text
        assert st.stats.rejected.get("tick_error:FloatingPointError") == 1
        # an IK that fails on every call: the feed hold cannot run either, so the stream stops at once
        st.load(plan)
        st.command(Command.START)
        cycles(50)
        st.corrector._kernel = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("injected: always"))
        n0 = len(status)
        sent = cycles(5)
        new = status[n0:]
        assert [m.state for m in new] == [State.FEED_HOLD, State.STOPPED] and all(m.reason == Reason.INTERNAL_ERROR for m in new)
        assert all(sp is not None for sp in sent)
        # and the node takes a new plan and runs it
        st.load(plan)
        st.command(Command.START)
        cycles(25)
        assert status[-1].state == State.RUNNING and st.corrector.state.tau > 0
    finally:
        sub.undeclare()
        st.close()
        node.close()
        s.close()


@pytest.mark.realtime
def test_bad_payloads_rejected_counted_and_stream_goes_on(plans):
    c = Cell(plans / "short")
    try:
        c.start()
        assert c.wait_for(lambda: len(c.setpoints) > 50, 60.0)
        good = encode(Control(1, 0.0, Command.PAUSE))
        nan = bytearray(encode(Wrench(1, 1.0, 1, False, np.zeros(6))))
        nan[-8:] = np.float64(np.nan).tobytes()
        rng = np.random.default_rng(0)
        bad = [bytes(nan), good[:10], b"", rng.bytes(72), rng.bytes(80), b"RN" + bytes([9]) + rng.bytes(60)]
        topics = ["ft/wrench", "robot/state", "tracker/tool/pose", "tracker/patient/pose", "control"]
        n0 = len(c.setpoints)
        for t in topics:
            for payload in bad:
                c.b.put(key("ronaf", *t.split("/")), payload)
        time.sleep(0.5)
        n1 = len(c.setpoints)
    finally:
        c.close()
    rejected = sum(c.streamer.stats.rejected.values())
    assert rejected >= len(topics) * len(bad) - len(topics)  # random bytes may collide with nothing valid
    assert n1 - n0 > 50  # the stream went on
    # the garbage "pause" never acted (a starved machine's stale-input pause is another matter)
    assert all(s.state != State.PAUSED or s.reason in Cell.STALE for s in c.status), [s.text for s in c.status]


@pytest.mark.realtime
def test_a_correction_beyond_the_envelope_is_clamped_before_it_is_published(plans):
    """A wrong tool calibration drags the burr 0.8 mm sideways (margin 0.3 mm): every published
    command keeps the expected burr within the margin of the plan, and the clamp is said."""
    plan = StreamPlan.from_dir(plans / "short")
    sim = SimCell()
    X_MT = make_pose(np.eye(3), np.array([0.0008, 0.0, 0.0])) @ invert_pose(sim.X_TM)  # a wrong tool calibration
    X_WD0 = plan.X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))
    cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt, envelope_margin=0.3e-3, max_correction=2e-3),
                          X_MT=X_MT, X_DI=invert_pose(X_WD0) @ plan.X_WI, tracker_gain=3.0)
    c = Cell(plans / "short", config=cfg)
    c.run_until(lambda: any(s.reason == Reason.ENVELOPE_CLAMP for s in c.status), 60, linger=0.3)
    from scipy.spatial import cKDTree

    tree = cKDTree(plan.p_I)
    X_IW = invert_pose(plan.X_WI)
    for s in c.setpoints:
        p_I = X_IW[:3, :3] @ s.p_cmd_W + X_IW[:3, 3]
        kk = min(s.index, plan.n - 1)
        offset = plan.p_I[kk] - plan.p_cmd_I[kk]  # the expected deflection at that row
        assert tree.query(p_I + offset)[0] < cfg.limits.envelope_margin + 0.15e-3
    assert not any(s.reason == Reason.ENVELOPE for s in c.status)


@pytest.mark.realtime
def test_moved_drb_pauses(plans):
    def shift(t):
        return make_pose(np.eye(3), np.array([0.0, 0.002 * min(max(t - 1.0, 0.0) / 0.5, 1.0), 0.0]))
    c = Cell(plans / "short", drift=shift)
    c.run_until(c.resuming_stale(lambda: any(s.state == State.PAUSED and s.reason == Reason.DRB_MOVED for s in c.status)), 60)
    # the first feed hold for a reason, and not a starved machine's (a busy machine may also say its
    # robot state came back, reason none, meanwhile)
    p = next(s for s in c.status if s.state == State.FEED_HOLD and s.reason not in Cell.STALE and s.reason != Reason.NONE)
    assert p.reason == Reason.DRB_MOVED and "re-register" in p.text


def test_plan_queryable_returns_what_ronaf_plan_writes(plans, tmp_path, monkeypatch):
    """A plan request names a mesh in the plans directory, or carries it; the reply is what ronaf
    plan writes. Nothing outside the plans directory is opened, oversize requests are refused, every
    refusal is answered and counted, and the streamer goes on."""
    import base64
    import os

    port = free_port()
    a = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
    served = tmp_path / "served"
    served.mkdir()
    (served / "disc.stl").write_bytes((plans / "disc.stl").read_bytes())
    os.symlink("/etc/hostname", served / "out.stl")
    st = Streamer(a, work_dir=tmp_path / "work", plans_dir=served)

    def ask(k, payload, timeout=120.0):
        r = list(b.get(key("ronaf", k), payload=payload, timeout=timeout))
        assert r, f"no reply to {k}"
        return r[0]

    def error(k, payload):
        r = ask(k, payload, 30.0)
        assert r.err is not None
        return json.loads(r.err.payload.to_bytes())["error"]

    try:
        time.sleep(0.5)
        reply = ask("plan", json.dumps({"shape": "disc.stl", "units": "mm"}).encode())
        got = unpack_plan(reply.ok.payload.to_bytes(), tmp_path / "got")
        for f in ("plan.csv", "joints.csv"):
            assert (got / f).read_text() == (plans / "full" / f).read_text()
        mesh = base64.b64encode((plans / "disc.stl").read_bytes()).decode()
        got2 = unpack_plan(ask("plan", json.dumps({"mesh": mesh, "format": "stl", "units": "mm"}).encode()).ok.payload.to_bytes(),
                           tmp_path / "got2")
        assert (got2 / "plan.csv").read_text() == (plans / "full" / "plan.csv").read_text()
        assert "not JSON" in error("plan", b"{not json")
        assert "bogus" in error("plan", json.dumps({"params": {"bogus": 1}}).encode())
        assert "no absolute path" in error("plan", json.dumps({"shape": "/etc/passwd"}).encode())
        assert "no absolute path" in error("plan", json.dumps({"shape": "../x.stl"}).encode())
        assert "out of the plans directory" in error("plan", json.dumps({"shape": "out.stl"}).encode())
        # the size limits, scaled down for the wire (tens of MB through loopback take minutes)
        import ronaf.compensation.service.plans as plans_mod
        import ronaf.compensation.service.streamer as streamer_mod

        monkeypatch.setattr(streamer_mod, "PLAN_REQUEST_MAX", 4096)
        monkeypatch.setattr(plans_mod, "RUN_REQUEST_MAX", 4096)
        assert "limit" in error("plan", b" " * 5000)
        assert "limit" in error("run", b"\0" * 5000)
        monkeypatch.undo()
        assert st.stats.rejected["plan_request"] == 6 and st.stats.rejected["run_request"] == 1
        r = ask("run", pack_plan(plans / "short"), 60.0)  # and it still takes a good one (at the real limits)
        assert r.ok is not None and json.loads(r.ok.payload.to_bytes())["rows"] == 1000
    finally:
        st.close()
        a.close()
        b.close()


STALE_WORDS = tuple(f"paused on the path ({w})" for w in ("F/T stale", "F/T silent", "robot state stale", "tracker silent",
                                                          "operator's client lost"))


@pytest.mark.slow
def test_nodes_in_separate_processes(plans, tmp_path):
    """ronaf serve (calibrated from the example files, as the README) and ronaf sim as processes;
    ronaf stream runs the plan to its end with the tracker correction on; the run is recorded to
    MCAP and ronaf replay reads it."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rec = tmp_path / "run.mcap"
    from tests.compensation.drivers.test_walkthrough import walkthrough

    cal = walkthrough(tmp_path)  # the example files' calibration: the tracker correction on, as the README's serve
    logs = [open(tmp_path / f"{n}.log", "w") for n in ("serve", "sim")]  # noqa: SIM115 - closed below
    serve = subprocess.Popen([sys.executable, "-m", "ronaf.compensation.cli.main", "serve", "--listen", ep, "--record", str(rec),
                              "--duration", "60", "--calibration", str(cal),
                              "--config", str(busy_config(tmp_path / "busy.toml"))],
                             cwd=ROOT, env=env, stderr=logs[0], text=True)
    sim = subprocess.Popen([sys.executable, "-m", "ronaf.compensation.cli.main", "sim", "--connect", ep,
                            "--plan", str(plans / "short"),
                            "--duration", "60", *BUSY_SIM], cwd=ROOT, env=env, stderr=logs[1], text=True)
    try:
        assert wait_for_line(tmp_path / "serve.log", "waiting for", 90), (tmp_path / "serve.log").read_text()
        assert wait_for_line(tmp_path / "sim.log", "ronaf sim:", 90), (tmp_path / "sim.log").read_text()
        time.sleep(0.5)  # the sim's session to the streamer's
        out = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "stream", str(plans / "short"),
                              "--connect", ep, "--timeout", "15"],
                             cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        said = [x for x in out.stderr.replace("\r", "\n").splitlines() if x and not x.startswith("streaming ")]
        for _ in range(3):  # a machine shared with the suite may starve a process past a stale limit: the run then
            if not any(w in out.stderr for w in STALE_WORDS):  # pauses, naming the input, and the operator resumes it
                break
            out = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "stream", "--resume",
                                  "--connect", ep, "--timeout", "15"], cwd=ROOT, env=env, capture_output=True, text=True,
                                 timeout=60)
            said += [x for x in out.stderr.replace("\r", "\n").splitlines() if x and not x.startswith("streaming ")]
        assert out.returncode == 0 and "outcome: finished" in out.stderr, said
    finally:
        end_processes(serve, sim)
        for f in logs:
            f.close()
    assert rec.is_file()
    rep = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "replay", str(rec)], cwd=ROOT, env=env,
                         capture_output=True, text=True)
    assert rep.returncode == 0 and "robot/setpoint" in rep.stdout and "status finished" in rep.stdout
    # the tracker correction on; a frame late on a starved machine turns it off for a moment, then it comes back on
    said = [ln for ln in rep.stdout.splitlines() if "tracker correction" in ln]
    assert said and said[-1].split()[-1] == "on" and "tracker correction on" in said[0], rep.stdout
    assert "audit  run" in rep.stdout and "audit  control  start" in rep.stdout and "accepted from" in rep.stdout, rep.stdout


def test_polled_nodes_in_one_session_validate_like_the_callbacks(plans):
    """The dry run's lockstep: streamer and sim node polled on one shared session. A put is handled
    only when polled, in order, on the polling thread; garbage is rejected and counted as in the
    callback path; setpoints come back to the node."""
    plan = StreamPlan.from_dir(plans / "short")
    s = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        sim = SimCell(dt=plan.dt)
        sim.force = PathForce(plan.X_WI, plan.p_I, plan.F_I, plan.dt)
        sim.reset(plan.q[0])
        node = SimNode(s, sim, ft_latest_only=True, polled=True)
        st = Streamer(s, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), polled=True)
        st.load(plan)
        step = node.tick()
        assert st.latest.robot is None  # nothing handled before the poll
        assert st.poll() >= 2 and st.latest.robot.seq == 1 and st.latest.ft is not None
        assert len(step.ft) == 4  # the sensor's four samples of the period; only the newest is published
        nan = bytearray(encode(Wrench(9, 1.0, 9, False, np.zeros(6))))
        nan[-8:] = np.float64(np.nan).tobytes()
        for payload in (bytes(nan), b"", b"RN\x01\x02"):
            s.put(key("ronaf", "ft", "wrench"), payload)
        assert st.poll() == 3 and sum(st.stats.rejected.values()) == 3
        assert st.latest.ft.counter == step.ft[-1].counter  # the valid sample stays the newest
        st.command(Command.START)
        sent = 0
        for _ in range(20):
            sp = st.tick(now=node.tick().t)
            st.poll()
            sent += node.poll()
            assert sp is not None and np.allclose(node.q_set, sp.q)
        assert sent == 20 and node.setpoints == 20
        st.close()
        node.close()
    finally:
        s.close()


def test_a_closed_streamer_and_its_corrector_are_freed(plans):
    """zenoh may hold a declared callback after undeclare returns (its threads drop it later); the
    nodes give it weak ones, so a closed streamer, with its corrector and ruckig's objects, does not
    outlive its last reference (nanobind reported those as leaked at exit). Here the session keeps
    every callback it was given, for good."""
    import gc
    import weakref

    class Holding:  # a session that never lets go of a callback
        def __init__(self, session):
            self.session, self.held = session, []

        def __getattr__(self, name):
            return getattr(self.session, name)

        def declare_subscriber(self, k, handler, **kw):
            self.held.append(handler)
            return self.session.declare_subscriber(k, handler, **kw)

        def declare_queryable(self, k, handler, **kw):
            self.held.append(handler)
            return self.session.declare_queryable(k, handler, **kw)

    plan = StreamPlan.from_dir(plans / "short")
    s = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        for polled in (False, True):
            session = Holding(s)
            st = Streamer(session, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt, envelope_margin=2e-3)), polled=polled)
            st.load(plan)
            node = SimNode(session, SimCell(seed=1), polled=polled)
            refs = weakref.ref(st), weakref.ref(st.corrector), weakref.ref(node)
            st.close()
            node.close()
            del st, node
            gc.collect()
            assert session.held and [r() for r in refs] == [None] * 3, polled
    finally:
        s.close()


def test_an_insecure_streamer_says_so_in_every_status(plans):
    """--insecure: every status the stream publishes carries the note (lockstep, no threads)."""
    from ronaf.compensation.service.loop import polled_handler

    plan = StreamPlan.from_dir(plans / "short")
    s, node, st = lockstep_pair(plan)
    st.status_note = "insecure: tcp/0.0.0.0:7447 unauthenticated"
    sub = s.declare_subscriber(key("ronaf", "status"), polled_handler())
    got = []
    try:
        lockstep_cycles(node, st, 100)  # the tare
        st.command(Command.START)
        lockstep_cycles(node, st, 50, sub, got)
        st.command(Command.STOP)
        lockstep_cycles(node, st, 400, sub, got)
    finally:
        sub.undeclare()
        st.close()
        node.close()
        s.close()
    assert len(got) >= 2, [m.text for m in got]
    assert all(m.text.endswith("[insecure: tcp/0.0.0.0:7447 unauthenticated]") for m in got), [m.text for m in got]


@pytest.mark.slow
@pytest.mark.realtime
def test_a_silent_operator_pauses_the_run_and_a_start_needs_a_heartbeat(plans):
    """The operator's client as an enabling switch: a start without its heartbeat is refused and
    said on the status; started with it, the run goes on while it beats; when it stops the run
    feed-holds and pauses, named, the arm holding still, and a resume needs a heartbeat again."""
    lim = SafetyLimits(dt=0.004)
    c = Cell(plans / "full", config=CorrectorConfig(limits=lim))
    try:
        time.sleep(0.3)
        c.b.put(key("ronaf", "control"), encode(Control(1, 0.0, Command.START)))
        assert c.wait_for(lambda: any("start refused: no heartbeat" in s.text for s in c.status), 20), [s.text for s in c.status]
        assert not any(s.state == State.RUNNING for s in c.status)
        c.start()  # the heartbeat, then the start
        assert c.wait_for(lambda: any(s.state == State.RUNNING for s in c.status), 20)
        time.sleep(1.0)  # running while it beats (a starved machine's stale-input pause resumed, as an operator would)
        assert c.wait_for(c.resuming_stale(lambda: c.status[-1].state in (State.RUNNING, State.HOLD)), 20)
        c.heartbeat.stop()
        lost = lambda: any(s.state == State.PAUSED and s.reason == Reason.OPERATOR_LOST for s in c.status)  # noqa: E731
        assert c.wait_for(lost, 20), [s.text for s in c.status]
        paused = next(s for s in c.status if s.state == State.PAUSED and s.reason == Reason.OPERATOR_LOST)
        assert paused.reason == Reason.OPERATOR_LOST and "operator" in paused.text, paused.text
        fh = next(s for s in c.status if s.reason == Reason.OPERATOR_LOST)  # never before the timeout: the age it says,
        assert float(fh.text.split("client for ")[1].split(" ms")[0]) >= lim.operator_timeout * 1e3, fh.text  # to the ms
        n = len(c.setpoints)
        time.sleep(0.3)
        held = [s.q for s in c.setpoints[n:]]
        assert len(held) > 10 and np.ptp(np.array(held), axis=0).max() < 1e-9  # paused: the setpoint stands still
        c.b.put(key("ronaf", "control"), encode(Control(2, 0.0, Command.RESUME)))
        assert c.wait_for(lambda: any("resume refused: no heartbeat" in s.text for s in c.status), 20)
        c.heartbeat = Heartbeat(c.b)  # a new ronaf stream --resume
        time.sleep(0.2)
        c.b.put(key("ronaf", "control"), encode(Control(3, 0.0, Command.RESUME)))
        k = len(c.status)
        assert c.wait_for(lambda: any(s.state == State.RUNNING for s in c.status[k:]), 20)
    finally:
        c.close()


@pytest.mark.realtime
def test_a_dead_tracker_feed_holds_after_its_silence_limit(plans):
    """With the tracker correction on, the tracker silenced for good: the correction goes off (as
    for an occlusion, which alone never holds: the realistic world's dry runs), then the stream
    feed-holds and pauses, named, after tracker_silent_cycles periods on the sensors' clock, never
    before."""
    plan = StreamPlan.from_dir(plans / "short")
    sim = SimCell()
    X_WD0 = plan.X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))
    lim = SafetyLimits(dt=plan.dt)
    cfg = CorrectorConfig(limits=lim, X_MT=invert_pose(sim.X_TM), X_DI=invert_pose(X_WD0) @ plan.X_WI)
    t_stop = 1.5
    c = Cell(plans / "short", config=cfg, tracker_enabled=lambda t: t < t_stop)
    # a starved machine may pause the run for another stale input first: resumed, as an operator would
    others = Cell.STALE - {int(Reason.TRACKER_SILENT)}
    c.run_until(c.resuming_stale(lambda: any(s.state == State.PAUSED and s.reason == Reason.TRACKER_SILENT for s in c.status),
                                 others), 60)
    fh = next((s for s in c.status if s.state == State.FEED_HOLD and s.reason == Reason.TRACKER_SILENT), None)
    assert fh is not None and "tracker silent for" in fh.text, [s.text for s in c.status]
    # never before the limit: the newest frame (captured before t_stop, sent after the tracker's
    # latency) older than tracker_silent_cycles whole periods
    age = float(fh.text.split("silent for ")[1].split(" ms")[0]) * 1e-3
    assert age > lim.tracker_silent_cycles * lim.dt and fh.t_source - age < t_stop
    assert any(s.reason == Reason.TRACKER_STALE for s in c.status)  # the correction went off first (4 frames)
