"""The streaming path: corrector step, F/T-to-setpoint latency over loopback zenoh, and setpoint
jitter over a long real-time run, each next to a raw zenoh ping-pong measured in the same run.

    python benchmarks/bench_service.py [--seconds 60]
"""

import argparse
import gc
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ronaf.compensation.cli.main import main as ronaf
from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.safety import SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.inputs import Latest, Sequencer
from ronaf.compensation.service.loop import lateness_summary
from ronaf.compensation.service.streamer import Streamer
from ronaf.compensation.service.wire import Command, Control, RobotState, Wrench, decode, encode, key
from ronaf.compensation.sim.cell import PathForce, SimCell
from ronaf.compensation.sim.simnode import cell_messages
from ronaf.models.poses import invert_pose


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(a):
    a = np.asarray(a) * 1e6
    return f"p50 {np.percentile(a, 50):7.1f} us  p99 {np.percentile(a, 99):7.1f} us  max {a.max():8.1f} us"


def sessions():
    port = free_port()
    a = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
    time.sleep(0.5)
    return a, b


def ping_pong(a, b, n=2000):
    """Raw zenoh: b publishes 64 B, a echoes, b receives; the round trip (two hops)."""
    got = threading.Event()
    a_pub = a.declare_publisher("bench/pong", express=True)  # express (no batching), as the sensor and setpoint publishers
    sub_a = a.declare_subscriber("bench/ping", lambda s: a_pub.put(s.payload.to_bytes()))
    sub_b = b.declare_subscriber("bench/pong", lambda s: got.set())
    pub = b.declare_publisher("bench/ping", express=True)
    time.sleep(0.3)
    rt = []
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        pub.put(b"x" * 64)
        got.wait(1.0)
        rt.append(time.perf_counter() - t0)
    sub_a.undeclare()
    sub_b.undeclare()
    return np.array(rt)


def make_plan():
    d = Path(tempfile.mkdtemp(prefix="ronaf-bench-"))
    ronaf(["plan", "dummy", "--out", str(d / "p"), "--no-picture"])
    return d / "p", StreamPlan.from_dir(d / "p")


def corrector_steps(plan, n=5000):
    """The step alone, on a busy stretch, with the tracker correction on (calibrated as the cell is):
    returns (all step times, those of cycles with a new tracker frame) in s."""
    cell = SimCell(dt=plan.dt)
    cell.force = PathForce(plan.X_WI, plan.p_I, plan.F_I, plan.dt)
    cell.reset(plan.q[0])
    cfg = CorrectorConfig(limits=SafetyLimits(dt=plan.dt), X_MT=invert_pose(cell.X_TM), X_DI=invert_pose(cell.X_WD0) @ plan.X_WI)
    corr = Corrector(plan, cell.robot, cfg)
    latest, seq = Latest(), Sequencer()
    out = corr.step(0.0)
    ts, frame = [], []
    start = int(np.argmax(np.linalg.norm(plan.F_I, axis=1))) - n  # a busy stretch
    corr.state.tau = max(start, 0) * plan.dt
    last_frame = None
    for k in range(n):
        step = cell.step(out.q)
        for _, m in cell_messages(step, seq):
            latest.take(m)
        tool = latest.tracker.get("tool")
        t0 = time.perf_counter()
        out = corr.step(step.t, latest.ft, latest.tracker, latest.robot, Command.START if k == 0 else None)
        ts.append(time.perf_counter() - t0)
        frame.append(tool is not None and tool.frame != last_frame)
        last_frame = tool.frame if tool is not None else None
    ts, frame = np.array(ts[10:]), np.array(frame[10:])
    return ts, ts[frame]


class _TimedPublisher:
    """Wraps the streamer's setpoint publisher: records when each put has returned (the setpoint
    is published: handed to zenoh, which sends it on the caller's thread for express publishers)."""

    def __init__(self, pub, stamps):
        self.pub, self.stamps = pub, stamps

    def put(self, data):
        self.pub.put(data)
        self.stamps.append(time.perf_counter())


def ft_to_setpoint(plan, a, b, clock="timer", n=2000):
    """Latency from an F/T sample published by b until the streamer (on a) has published the
    setpoint computed with it (one hop + one cycle: the issue's measure), and until b has received
    it (a second hop, as the robot would). clock "timer": the sample wakes a tick thread (the
    timer's loop, woken at once instead of at its next period); clock "ft": the streamer's own F/T
    clock runs the cycle in the subscriber (one sample per period here, so every sample starts a
    cycle). Returns (to published, to received) in s."""
    st = Streamer(a, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), clock=clock)
    st.load(plan)
    published = []
    st._pubs["setpoint"] = _TimedPublisher(st._pubs["setpoint"], published)
    got = threading.Event()
    sub = b.declare_subscriber(key("ronaf", "robot", "setpoint"), lambda s: got.set())
    wake, quit_ = threading.Event(), threading.Event()
    last_t = [0.0]

    def on_ft(s):
        last_t[0] = decode(s.payload.to_bytes()).t_source
        wake.set()

    def ticker():
        while not quit_.is_set():
            if wake.wait(0.1):
                wake.clear()
                st.tick(now=last_t[0])

    trig = a.declare_subscriber(key("ronaf", "ft", "wrench"), on_ft) if clock == "timer" else None
    th = threading.Thread(target=ticker, daemon=True)
    if clock == "timer":
        th.start()
    pub_ft = b.declare_publisher(key("ronaf", "ft", "wrench"), express=True)  # as ronaf sim publishes
    pub_robot = b.declare_publisher(key("ronaf", "robot", "state"), express=True)
    b.put(key("ronaf", "robot", "state"), encode(RobotState(1, 0.0, plan.q[0])))
    time.sleep(0.3)
    b.put(key("ronaf", "ft", "wrench"), encode(Wrench(1, 0.0, 1, False, np.zeros(6))))
    time.sleep(0.1)
    b.put(key("ronaf", "control"), encode(Control(1, 0.0, Command.START)))
    time.sleep(0.1)
    lat, lat_pub = [], []
    for k in range(n):
        got.clear()
        published.clear()
        t = (k + 2) * plan.dt
        pub_robot.put(encode(RobotState(k + 2, t, plan.q[0])))
        t0 = time.perf_counter()
        pub_ft.put(encode(Wrench(k + 2, t, k + 2, False, np.array([0.5, 0, 2.0, 0, 0, 0]))))
        if got.wait(1.0):
            lat.append(time.perf_counter() - t0)
            if published:
                lat_pub.append(published[0] - t0)
    quit_.set()
    if trig is not None:
        trig.undeclare()
    sub.undeclare()
    st.close()
    return np.array(lat_pub), np.array(lat)


def realtime(plan_dir, plan, seconds):
    """The streamer in this process, the simulated cell as a separate ``ronaf sim`` process (as a
    real cell would be), over loopback for ``seconds`` of real time at the controller rate."""
    import os
    import subprocess
    import sys

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    root = Path(__file__).resolve().parents[1]
    a = zenoh.open(make_config(listen=[ep]))
    sim = subprocess.Popen([sys.executable, "-m", "ronaf.compensation.cli.main", "sim", "--connect", ep, "--plan", str(plan_dir),
                            "--duration", str(seconds + 10)], cwd=root, env=dict(os.environ, PYTHONPATH=str(root)),
                           stderr=subprocess.DEVNULL)
    st = Streamer(a, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)))
    st.load(plan)
    arrivals = []
    probe = zenoh.open(make_config(connect=[ep]))
    sub = probe.declare_subscriber(key("ronaf", "robot", "setpoint"), lambda s: arrivals.append(time.perf_counter()))
    time.sleep(4.0)
    stop = threading.Event()
    th = threading.Thread(target=st.run, args=(stop,))
    th.start()
    time.sleep(0.3)
    probe.put(key("ronaf", "control"), encode(Control(1, 0.0, Command.START)))
    time.sleep(seconds)
    stop.set()
    th.join()
    sim.terminate()
    sim.wait()
    sub.undeclare()
    st.close()
    probe.close()
    a.close()
    return st.stats, np.diff(arrivals)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    plan_dir, plan = make_plan()
    a, b = sessions()
    pp = ping_pong(a, b)
    print(f"raw zenoh ping-pong 64 B (two hops)      {pct(pp)}")
    gc.freeze()  # the plan and sessions are long-lived: keep them out of the cyclic collector's scans
    cs, cs_frame = corrector_steps(plan)
    print(f"corrector step (busy stretch, dummy plan) {pct(cs)}")
    print(f"  of which cycles with a tracker frame    {pct(cs_frame)}   ({len(cs_frame)} of {len(cs)})")
    for clock, how in (("timer", "timer clock: the sample wakes the tick thread"),
                       ("ft", "F/T clock: the cycle runs in the subscriber")):
        lat_pub, lat = ft_to_setpoint(plan, a, b, clock)
        print(f"F/T published -> setpoint published      {pct(lat_pub)}   ({how})")
        print(f"F/T published -> setpoint received       {pct(lat)}   (... and one more hop to the robot side)")
    pp2 = ping_pong(a, b)
    print(f"raw zenoh ping-pong again                {pct(pp2)}")
    a.close()
    b.close()
    stats, gaps = realtime(plan_dir, plan, args.seconds)
    s = lateness_summary(stats)
    print(f"real time {args.seconds:.0f} s at {1 / plan.dt:.0f} Hz: {stats.sent} setpoints, deadline misses "
          f"{s['deadline_misses']}, "
          f"tick lateness p50 {s['late_p50_us']:.0f} us p99 {s['late_p99_us']:.0f} us max {s['late_max_us']:.0f} us")
    print(f"setpoint inter-arrival at the robot side  p50 {np.percentile(gaps, 50) * 1e3:.3f} ms  p99 "
          f"{np.percentile(gaps, 99) * 1e3:.3f} ms  max {gaps.max() * 1e3:.3f} ms  (std {gaps.std() * 1e3:.3f} ms)")


if __name__ == "__main__":
    main()
