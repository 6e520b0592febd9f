"""Faults a cell lives through, with real processes on loopback: the operator's client killed, the
streamer killed while it records, the robot left without setpoints."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ronaf.compensation.online.safety import Reason
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.wire import State, decode, key
from tests.compensation.service.conftest import BUSY_SIM, free_port, wait_for

ROOT = Path(__file__).resolve().parents[3]
CLI = [sys.executable, "-m", "ronaf.compensation.cli.main"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


class Proc:
    """A ronaf process whose stderr lines are kept (read on a thread, so it never blocks)."""

    def __init__(self, *args) -> None:
        self.p = subprocess.Popen(CLI + [str(a) for a in args], cwd=ROOT, env=ENV, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.extend(x for x in line.replace("\r", "\n").splitlines() if x.strip())

    def said(self, text: str) -> bool:
        return any(text in x for x in self.lines)

    def end(self, sig=signal.SIGINT, timeout: float = 30.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            return self.p.wait(timeout=10)
        finally:
            self._t.join(timeout=5)


@pytest.mark.slow
def test_the_operator_killed_pauses_the_streamer_killed_holds_the_robot_and_the_recording_is_repaired(plans, tmp_path):
    """ronaf serve --record and ronaf sim as processes. ronaf stream killed with SIGKILL mid-run:
    the streamer pauses the run (operator lost) and the arm stands still; ronaf stream --resume goes
    on. ronaf serve killed with SIGKILL: the robot holds within its watchdog, says so, and its
    measured joints stand still; the recording left behind is repaired into an MCAP that the mcap
    library opens, holding the run up to its last second."""
    from mcap.reader import make_reader

    ep = f"tcp/127.0.0.1:{free_port()}"
    rec = tmp_path / "run.mcap"
    procs = []
    status, states = [], []
    client = zenoh.open(make_config(connect=[ep]))
    subs = [client.declare_subscriber(key("ronaf", "status"),
                                      lambda s: status.append((time.monotonic(), decode(s.payload.to_bytes())))),
            client.declare_subscriber(key("ronaf", "robot", "state"),
                                      lambda s: states.append((time.monotonic(), decode(s.payload.to_bytes()))))]
    try:
        serve = Proc("serve", "--listen", ep, "--record", rec)
        procs.append(serve)
        sim = Proc("sim", "--connect", ep, "--plan", plans / "full")
        procs.append(sim)
        assert wait_for(lambda: serve.said("waiting for a plan"), 90), serve.lines
        assert wait_for(lambda: len(states) > 10, 60), sim.lines  # the robot reports, the session is up
        stream = Proc("stream", plans / "full", "--connect", ep)
        procs.append(stream)
        assert wait_for(lambda: any(m.state == State.RUNNING for _, m in status), 60), stream.lines
        time.sleep(1.5)
        stream.end(signal.SIGKILL)
        t_kill = time.monotonic()
        assert wait_for(lambda: any(m.state == State.PAUSED for _, m in status), 30), [m.text for _, m in status]
        t_paused, paused = next((t, m) for t, m in status if m.state == State.PAUSED)
        assert paused.reason == Reason.OPERATOR_LOST and "operator" in paused.text, paused.text
        assert t_paused > t_kill  # after the kill, never before
        fh = next(m for _, m in status if m.reason == Reason.OPERATOR_LOST)  # its feed hold says the heartbeat's age
        assert float(fh.text.split("client for ")[1].split(" ms")[0]) >= 500.0, fh.text  # said to the millisecond
        # paused: the commanded arm stands still
        n = len(states)
        assert wait_for(lambda: len(states) > n + 50, 30)
        q = np.array([m.q for _, m in states[n:]])
        assert np.ptp(q, axis=0).max() < 2e-5, np.ptp(q, axis=0)  # rad: encoder noise and the servo settling

        resume = Proc("stream", "--resume", "--connect", ep)
        procs.append(resume)
        k = len(status)
        assert wait_for(lambda: any(m.state == State.RUNNING for _, m in status[k:]), 60), resume.lines
        time.sleep(2.0)  # the run goes on
        moving = np.array([m.q for _, m in states[-50:]])
        assert np.ptp(moving, axis=0).max() > 1e-5  # running again: the arm moves along the plan

        serve.end(signal.SIGKILL)
        t_dead = time.monotonic()
        assert wait_for(lambda: sim.said("robot hold"), 30), sim.lines
        time.sleep(0.5)
        after = np.array([m.q for t, m in states if t > t_dead + 0.2])
        assert len(after) > 20 and np.ptp(after, axis=0).max() < 2e-5, np.ptp(after, axis=0)  # held, standing still
        resume.end(signal.SIGINT)
        assert sim.end() == 0
        assert any("held 1 times" in x or "held 2 times" in x for x in sim.lines), sim.lines[-5:]

        assert not rec.exists()  # the streamer never closed it: the left-over file is beside it
        left = list(tmp_path.glob(".run.mcap.*.tmp"))
        assert len(left) == 1
        out = subprocess.run(CLI + ["record", "repair", str(rec)], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        with open(rec, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None
            msgs = [(ch.topic, m) for _, ch, m in reader.iter_messages()]
        topics = {t for t, _ in msgs}
        assert {key("ronaf", "robot", "setpoint"), key("ronaf", "status"), key("ronaf", "ft", "wrench")} <= topics
        last = max(m.log_time for _, m in msgs) / 1e9
        wall_dead = time.time() - (time.monotonic() - t_dead)  # the kill on the wall clock
        assert last > wall_dead - 1.0, (wall_dead - last)  # everything up to its last second
        texts = [decode(m.data).text for t, m in msgs if t == key("ronaf", "status")]
        assert any("operator" in x for x in texts)
        assert not left[0].exists()
    finally:
        for s in subs:
            s.undeclare()
        client.close()
        for p in procs:
            p.end(signal.SIGKILL, timeout=10)


@pytest.mark.slow
def test_a_router_restarted_mid_run_pauses_the_stream_until_the_operator_resumes_it(plans, tmp_path):
    """Every process a client of one router (nothing passes but through it). The router killed and
    started again mid-run: the robot holds, the stream pauses and stays paused after everything has
    reconnected, the gap is said; ronaf stream --resume goes on from where the robot stands, with
    finite setpoints, and the robot follows again."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    client_toml = tmp_path / "client.toml"
    client_toml.write_text('[zenoh]\nmode = "client"\n')
    procs = []
    status, states, setpoints = [], [], []
    try:
        router = Proc("router", "--listen", ep)
        procs.append(router)
        assert wait_for(lambda: router.said("listening"), 60), router.lines
        serve = Proc("serve", "--connect", ep, "--config", client_toml)
        # the robot's watchdog at 25 cycles: a setpoint 12 ms late on a machine shared with the suite would
        # hold it for good in the resumed run (the 3-cycle hold itself: test_guard.py)
        sim = Proc("sim", "--connect", ep, "--plan", plans / "full", "--config", client_toml, *BUSY_SIM)
        procs += [serve, sim]
        assert wait_for(lambda: serve.said("waiting for a plan"), 90), serve.lines
        assert wait_for(lambda: sim.said("ronaf sim:"), 90), sim.lines
        watcher = zenoh.open(make_config("client", connect=[ep]))
        subs = [watcher.declare_subscriber(key("ronaf", "status"),
                                           lambda s: status.append((time.monotonic(), decode(s.payload.to_bytes())))),
                watcher.declare_subscriber(key("ronaf", "robot", "state"),
                                           lambda s: states.append((time.monotonic(), decode(s.payload.to_bytes())))),
                watcher.declare_subscriber(key("ronaf", "robot", "setpoint"),
                                           lambda s: setpoints.append(decode(s.payload.to_bytes())))]
        assert wait_for(lambda: len(states) > 10, 60)
        stream = Proc("stream", plans / "full", "--connect", ep, "--config", client_toml)
        procs.append(stream)
        assert wait_for(lambda: any(m.state == State.RUNNING for _, m in status), 60), stream.lines + serve.lines[-5:]
        time.sleep(1.5)
        router.end(signal.SIGKILL)
        t_cut = time.monotonic()
        assert wait_for(lambda: sim.said("robot hold"), 30), sim.lines
        time.sleep(1.0)
        router2 = Proc("router", "--listen", ep)
        procs.append(router2)
        assert wait_for(lambda: any(t > t_cut for t, _ in states), 60), "nothing came back through the new router"
        # said on the status too, but a status put before this watcher's subscription is back through
        # the new router is lost to it: the streamer's log is where it always is
        assert wait_for(lambda: serve.said("robot state back after"), 30), serve.lines[-10:]
        time.sleep(2.0)  # everything reconnected: the stream does not go on by itself
        back = [m for t, m in status if t > t_cut]
        assert not any(m.state == State.RUNNING for m in back), [m.text for m in back]
        gap = next(x for x in serve.lines if "robot state back after" in x)
        assert int(gap.split("after ")[1].split(" ms")[0]) > 900, gap  # the router was gone for a second at least
        # the robot does not go on by itself: two seconds of the plan would move it ~10 mm (~1e-2 rad);
        # re-arming where it stands may settle it by a few tenths of a mrad
        q_still = np.array([m.q for t, m in states if t > time.monotonic() - 1.5])
        assert len(q_still) > 20 and np.ptp(q_still, axis=0).max() < 1e-3, np.ptp(q_still, axis=0)

        k = len(status)
        resume = Proc("stream", "--resume", "--connect", ep, "--config", client_toml)
        procs.append(resume)
        assert wait_for(lambda: any(m.state == State.RUNNING for _, m in status[k:]), 60), resume.lines
        resumed = next(m for _, m in status[k:] if m.state == State.RUNNING)
        assert "from where the robot stands" in resumed.text, resumed.text
        mm_back = float(resumed.text.split("stands, ")[1].split(" mm")[0])
        assert 0.0 <= mm_back < 3.0, resumed.text  # a second of milling at 5 mm/s, at most, and the stop
        assert wait_for(lambda: sim.said("robot rearmed"), 30), sim.lines

        def moving() -> bool:  # the robot follows the resumed run (however slow the machine is to show it)
            q = np.array([m.q for _, m in states[-100:]])
            return len(q) > 1 and np.ptp(q, axis=0).max() > 1e-5

        assert wait_for(moving, 30), ("the robot does not follow the resumed run", [m.text for _, m in status[k:]],
                                      sim.lines[-10:], serve.lines[-10:], resume.lines[-10:], len(states))
        assert all(np.all(np.isfinite(m.q)) for m in setpoints)  # (the robot may refuse the late setpoints of a
        # feed hold still coming to rest after the reconnect: it re-armed on the paused stream, above)
        for s in subs:
            s.undeclare()
        watcher.close()
    finally:
        for p in procs:
            p.end(signal.SIGKILL, timeout=10)


def test_a_recording_is_on_disk_within_its_flush_time_and_a_failing_one_stops_without_stopping_anything(tmp_path):
    """Messages written more than FLUSH_S ago are in the file's complete chunks (what a SIGKILL
    leaves); a path that cannot be written is refused at start by name; a write failing mid-run (a
    full disk) stops the recording, says why, and raises nothing into the stream."""
    import errno

    from ronaf.compensation.service.recording import FLUSH_S, Recorder, read_recording, recording_in_progress
    from ronaf.compensation.service.wire import Setpoint, encode
    from ronaf.models.errors import RonafValueError

    sp = encode(Setpoint(1, 0.5, 3, State.RUNNING, np.zeros(6), np.zeros(3)))
    rec = Recorder(tmp_path / "run.mcap")
    for i in range(50):
        rec.write("ronaf/ronaf/robot/setpoint", sp, i * 0.004)
    time.sleep(FLUSH_S + 0.1)
    rec.write("ronaf/ronaf/robot/setpoint", sp, 1.0)  # the first write after FLUSH_S closes the chunk
    on_disk = list(read_recording(recording_in_progress(tmp_path / "run.mcap"), in_progress=True))
    assert len(on_disk) == 51

    class Full:
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            pass

    rec._f = Full()
    rec._w._Writer__stream = rec._f  # the disk fills up under the writer
    time.sleep(FLUSH_S + 0.1)
    rec.write("ronaf/ronaf/robot/setpoint", sp, 2.0)  # never raises
    rec.write("ronaf/ronaf/robot/setpoint", sp, 2.004)
    assert rec.error is not None and "No space left on device" in rec.error and "51 messages are on disk" in rec.error
    rec.close()
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(RonafValueError, match="cannot record to .*a_file/run.mcap"):
        Recorder(tmp_path / "a_file" / "run.mcap")
    with pytest.raises(RonafValueError, match="it is a directory"):
        Recorder(tmp_path)


def test_tick_lateness_is_kept_in_constant_memory_with_its_quantiles():
    """A loop's lateness over a long run (half an hour is 450 000 ticks) in a fixed histogram: its
    median and 99th percentile within the bins' 5 %, its maximum exact."""
    from ronaf.compensation.service.loop import Lateness

    x = np.random.default_rng(3).lognormal(np.log(20e-6), 1.0, 200_000)
    lat = Lateness()
    size = lat.counts.nbytes
    for v in x:
        lat.add(float(v))
    assert lat.counts.nbytes == size and len(lat) == len(x) and lat.max == x.max()
    width = 10 ** (1 / Lateness.BINS_PER_DECADE)  # one bin: the quantile is its upper edge
    for q in (0.5, 0.99):
        assert np.percentile(x, 100 * q) / width <= lat.quantile(q) <= width ** 2 * np.percentile(x, 100 * q)


def test_a_plan_replaced_in_the_streamer_is_freed(plans):
    """Loading one plan after another keeps one: the plan and corrector before are freed (load
    freezes what lives, for short collector scans; the replaced ones are in no cycle)."""
    import weakref

    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.service.streamer import Streamer

    s = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    st = Streamer(s)
    try:
        st.load(StreamPlan.from_dir(plans / "short"))
        old = weakref.ref(st.corrector), weakref.ref(st.plan)
        st.load(StreamPlan.from_dir(plans / "short"))
        assert old[0]() is None and old[1]() is None
    finally:
        st.close()
        s.close()
