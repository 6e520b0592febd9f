"""The robot controller bridges: KUKA RSI and Staubli's VAL3 server, against fake controllers written
from the protocols' layouts (controllers.py): in one process, telegram by telegram, and as a cell
on loopback where every piece is its own process (ronaf serve, ronaf sim as the sensors, the bridge,
ronaf stream)."""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ronaf.compensation.drivers.rsi import RsiBridge, parse_telegram, reply
from ronaf.compensation.drivers.staubli import MessageReader, robot_status, stop_trajectory, trajectory_point
from ronaf.compensation.online.messages import ROBOT_FAULTS, RobotState
from ronaf.compensation.online.safety import Reason
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.wire import State, WireError, decode, encode
from ronaf.models.robot import Robot
from tests.compensation.drivers.controllers import FakeKuka, FakeVal3
from tests.compensation.service.conftest import busy_config, end_processes, free_port, wait_for, wait_for_line

ROOT = Path(__file__).resolve().parents[3]
CLI = [sys.executable, "-m", "ronaf.compensation.cli.main"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

TELEGRAM = (b'<Rob Type="KUKA"><Delay D="3"/><ASPos A1="10.5" A2="-90" A3="90" A4="0" A5="45" A6="0"/>'
            b'<RIst X="1" Y="2" Z="3" A="0" B="0" C="0"/><AIPos A6="0.01" A5="45" A4="0" A3="90" A2="-90" A1="10.4"/>'
            b'<IPOC>4208915520</IPOC></Rob>')


def test_an_rsi_telegram_is_read_in_any_order_and_its_reply_echoes_the_ipoc():
    tel = parse_telegram(TELEGRAM)
    assert tel.ipoc == 4208915520 and tel.delay == 3
    assert np.allclose(tel.aipos, [10.4, -90, 90, 0, 45, 0.01]) and np.allclose(tel.aspos, [10.5, -90, 90, 0, 45, 0])
    out = reply(tel.ipoc, np.array([0.1, -0.2, 0, 0, 0, 1e-6]), "ronaf")
    assert out.startswith(b'<Sen Type="ronaf"><AK A1="0.100000" A2="-0.200000"') and b"<IPOC>4208915520</IPOC></Sen>" in out
    for bad, what in ((b"<Rob><IPOC>1</IPOC>", "not XML"), (b"<Sen><IPOC>1</IPOC></Sen>", "<Rob> expected"),
                      (b"<Rob><AIPos A1='1'/></Rob>", "IPOC"), (b'<Rob><AIPos A1="1"/><IPOC>5</IPOC></Rob>', "AIPos"),
                      (b'<Rob><AIPos A1="nan" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>5</IPOC></Rob>', "NaN")):
        with pytest.raises(WireError, match=what):
            parse_telegram(bad)


class Inbox:
    """The streamer's side, set by hand: the newest setpoint (rad) and whether its streamer is at rest."""

    def __init__(self):
        self.q, self.at_rest = None, None

    def put(self, q, at_rest=False):
        self.q, self.at_rest = np.asarray(q, float), at_rest

    def take(self):
        q, self.q = self.q, None
        return q, self.at_rest


def telegram(ipoc, deg):
    a = " ".join(f'A{i + 1}="{v:.6f}"' for i, v in enumerate(deg))
    return f"<Rob><AIPos {a}/><ASPos {a}/><IPOC>{ipoc}</IPOC></Rob>".encode()


def ak_of(data):
    import re

    return np.array([float(v) for v in re.findall(rb'A\d="([-0-9.]+)"', data)])


def test_the_rsi_bridge_follows_holds_within_three_cycles_and_refuses_late_setpoints_and_jumps():
    """Telegram by telegram: AK = the setpoint less where the axes were at the first telegram; three
    telegrams without a setpoint hold the last AK; a running streamer's setpoint after that is
    refused, a resting streamer's where the robot holds re-arms; a jump beyond --max-step-deg holds."""
    q0 = np.array([10.0, -80.0, 95.0, 0.0, 40.0, 5.0])
    inbox = Inbox()
    bridge = RsiBridge(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), inbox, None, max_step_deg=0.5, log=lambda t: None)
    ipoc = 100
    def tick(deg=q0):
        nonlocal ipoc
        ipoc += 4
        out, tel, ev = bridge.answer(telegram(ipoc, deg), now=ipoc * 1e-3)  # the telegrams' own 4 ms clock
        assert f"<IPOC>{ipoc}</IPOC>".encode() in out
        return ak_of(out), ev

    assert np.all(tick()[0] == 0)  # no setpoint yet: no correction
    inbox.put(np.radians(q0), at_rest=True)  # the streamer idle where the robot stands: the start
    assert np.allclose(tick()[0], 0, atol=1e-9)
    for k in range(1, 6):  # the stream moves joint 1 by 0.01 degree per cycle
        inbox.put(np.radians(q0 + [0.01 * k, 0, 0, 0, 0, 0]))
        ak, _ = tick()
        assert ak[0] == pytest.approx(0.01 * k, abs=1e-6) and np.allclose(ak[1:], 0, atol=1e-9)
    held = ak
    evs = [tick()[1] for _ in range(3)]  # the streamer died
    assert [e.kind if e else None for e in evs] == [None, None, "hold"]
    inbox.put(np.radians(q0 + [0.06, 0, 0, 0, 0, 0]))  # a late setpoint of a running streamer
    ak, ev = tick()
    assert np.allclose(ak, held) and ev.kind == "refused"
    inbox.put(np.radians(q0 + held), at_rest=True)  # paused where the robot holds, then resumed
    ak, ev = tick()
    assert ev.kind == "rearmed" and np.allclose(ak, held, atol=1e-6)
    inbox.put(np.radians(q0 + held + [0, 0.6, 0, 0, 0, 0]))  # 0.6 degree in one cycle
    ak, ev = tick()
    assert ev.kind == "hold" and "max-step-deg" in ev.text and np.allclose(ak, held, atol=1e-6)
    inbox.put(np.radians(q0 + held + [0, 0.01, 0, 0, 0, 0]))
    assert np.allclose(tick()[0], held, atol=1e-6)  # held: no setpoint of a running streamer moves it
    assert bridge.stats.holds == 2 and bridge.stats.jumps == 1 and bridge.stats.telegrams == 14


def test_simple_message_points_and_status_as_the_val3_server_reads_them():
    data = trajectory_point(7, np.array([0.1, -0.2, 0.3, 0, 0, 1.5]), 0.25, 0.004)
    n, t, c, r = struct.unpack_from("<iiii", data)
    assert (n, t, c, r) == (len(data) - 4, 11, 2, 0)
    v = struct.unpack_from("<i10fff", data, 16)
    assert v[0] == 7 and np.allclose(v[1:7], [0.1, -0.2, 0.3, 0, 0, 1.5], atol=1e-7) and v[7:11] == (0, 0, 0, 0)
    assert v[11] == pytest.approx(0.25) and v[12] == pytest.approx(0.004)
    assert struct.unpack_from("<i", stop_trajectory(), 16)[0] == -4
    swapped = trajectory_point(7, np.zeros(6), 0.1, 0.004, swap=True)
    assert struct.unpack_from(">iiiii", swapped) == (len(data) - 4, 11, 2, 0, 7)
    status = struct.pack("<iiii7i", 40, 13, 1, 0, 1, 1, 0, 0, 0, 2, 0)  # drives on, e-stopped, motion not possible
    m = MessageReader().feed(status[:10])
    assert m == []
    st = robot_status(MessageReader().feed(status)[0])
    assert st.e_stopped == 1 and st.flags == 1 | 4
    assert {ROBOT_FAULTS[b] for b in (1, 4)} == {"e-stopped", "motion not possible"}
    with pytest.raises(WireError, match="byte order"):
        MessageReader().feed(struct.pack(">i", 40) + b"\0" * 40)


# ---------------------------------------------------------------------------- a cell on loopback
def off_plan(plan, qs):
    """How far (m) the burr centre at each of the joints ``qs`` lies from the planned path (its
    nearest planned centre, on the plan's own joints)."""
    robot = Robot()
    planned = np.array([robot.X_WT(q)[:3, 3] for q in plan.q])
    return np.array([np.min(np.linalg.norm(planned - robot.X_WT(q)[:3, 3], axis=1)) for q in qs])


def _start(procs, logs, tmp_path, name, *args):
    logs.append(open(tmp_path / f"{name}.log", "w"))  # noqa: SIM115 - closed at the end
    procs.append(subprocess.Popen(CLI + [str(a) for a in args], cwd=ROOT, env=ENV, stderr=logs[-1]))
    return procs[-1]


def _cell(tmp_path, plans, ep, procs, logs, bridge_args):
    """serve (listening), sim as the F/T and tracker, the bridge; a watcher session on the status and
    the bridge's status documents. Returns (watcher, subscribers, status list, bridge documents)."""
    # no real-time priority: on a machine shared with the suite these processes take no core from other tests'
    # (the bridges' timing on real-time settings: benchmarks/bench_rsi.py)
    _start(procs, logs, tmp_path, "serve", "serve", "--listen", ep, "--duration", "120", "--no-realtime",
           "--config", busy_config(tmp_path / "busy.toml"))
    assert wait_for_line(tmp_path / "serve.log", "waiting for", 90), (tmp_path / "serve.log").read_text()
    watcher = zenoh.open(make_config(connect=[ep]))
    status, docs, seen = [], [], set()
    subs = [watcher.declare_subscriber("ronaf/ronaf/status", lambda s: status.append(decode(s.payload.to_bytes()))),
            watcher.declare_subscriber("ronaf/ronaf/robot/bridge", lambda s: docs.append(json.loads(s.payload.to_bytes()))),
            watcher.declare_subscriber("ronaf/ronaf/ft/wrench", lambda s: seen.add("ft")),
            watcher.declare_subscriber("ronaf/ronaf/robot/state", lambda s: seen.add("robot"))]
    _start(procs, logs, tmp_path, "sim", "sim", "--plan", plans / "short", "--sensors", "ft,tracker", "--connect", ep,
           "--duration", "120", "--no-realtime")
    # the bridge's watchdog at 1 s: a machine shared with the rest of the suite can starve a process for a tenth
    # of a second (the 3-cycle hold itself: test_the_rsi_bridge_follows_holds_within_three_cycles...)
    _start(procs, logs, tmp_path, "bridge", "robot", *bridge_args, "--connect", ep, "--duration", "120", "--hold-cycles", "250",
           "--no-realtime")
    assert wait_for_line(tmp_path / "sim.log", "ronaf sim:", 90), (tmp_path / "sim.log").read_text()
    assert wait_for_line(tmp_path / "bridge.log", "Ctrl-C to stop", 60), (tmp_path / "bridge.log").read_text()
    return watcher, subs, status, docs, seen


STALE = {Reason.FT_STALE_FEED_HOLD, Reason.ROBOT_STALE, Reason.OPERATOR_LOST, Reason.TRACKER_SILENT}


def until(pred, status, ep, timeout, procs):
    """Wait for ``pred()``; a run a starved machine paused for a stale input (as it must) is resumed,
    as an operator would (``ronaf stream --resume``, added to ``procs``), up to three times."""
    for _ in range(4):
        if wait_for(lambda: pred() or _stale_pause(status), timeout):
            if pred():
                return True
            n = len(status)
            procs.append(subprocess.Popen(CLI + ["stream", "--resume", "--connect", ep, "--timeout", "30"], cwd=ROOT,
                                          env=ENV, stderr=subprocess.DEVNULL))
            wait_for(lambda: any(s.state == State.RUNNING for s in status[n:]), timeout)
    return pred()


def _stale_pause(status):
    changes = [s for s in status if s.reason != Reason.NONE]
    return bool(changes) and changes[-1].state == State.PAUSED and changes[-1].reason in STALE


def _logs(tmp_path):
    return "\n".join(f"--- {n}\n" + (tmp_path / f"{n}.log").read_text()[-2000:] for n in ("serve", "sim", "bridge"))


@pytest.mark.slow
def test_kuka_rsi_on_loopback_follows_the_stream_and_counts_late_replies(plans, tmp_path):
    """A fake KUKA controller (telegrams every 4 ms) behind ``ronaf robot rsi``: every telegram answered
    with its IPOC, AK moving with the stream's setpoints; the bridge stopped for 0.2 s: the
    controller counts late replies, and the bridge reports both its own late replies and the
    controller's count."""
    plan = StreamPlan.from_dir(plans / "short")
    ep, udp = f"tcp/127.0.0.1:{free_port()}", free_port()
    procs, logs, kuka, watcher, subs = [], [], None, None, []
    try:
        watcher, subs, status, docs, seen = _cell(tmp_path, plans, ep, procs, logs,
                                                  ["rsi", "--port", udp, "--bind", "127.0.0.1"])
        kuka = FakeKuka(("127.0.0.1", udp), np.degrees(plan.q[0]))
        assert wait_for(lambda: kuka.answered > 50 and seen == {"ft", "robot"}, 30), _logs(tmp_path)
        time.sleep(0.5)  # the streamer's subscriptions have them too
        stream = subprocess.Popen(CLI + ["stream", str(plans / "short"), "--connect", ep, "--timeout", "30"], cwd=ROOT,
                                  env=ENV, stderr=subprocess.PIPE, text=True)
        assert wait_for(lambda: any(s.state == State.RUNNING for s in status), 60), [s.text for s in status] + [_logs(tmp_path)]
        assert until(lambda: kuka.aks and np.max(np.abs(kuka.aks[-1][1])) > 0.05, status, ep, 30, procs), _logs(tmp_path)
        late_before = kuka.late
        bridge = procs[2]
        bridge.send_signal(signal.SIGSTOP)
        time.sleep(0.4)
        bridge.send_signal(signal.SIGCONT)
        answered = kuka.answered
        assert wait_for(lambda: kuka.answered > answered + 10, 30), _logs(tmp_path)  # the bridge answers again
        late_after = kuka.late  # the count the telegrams the bridge reads from now on carry at least
        _, err = stream.communicate(timeout=90)
    finally:
        if kuka is not None:
            kuka.close()
        end_processes(*procs, timeout=30)
        for f in logs:
            f.close()
        for s in subs:
            s.undeclare()
        if watcher is not None:
            watcher.close()
    assert kuka.wrong_ipoc == 0
    assert kuka.late - late_before >= 25  # 0.4 s stopped: 100 telegrams without their reply in time
    # AK is the setpoint less where the axes were at the first telegram: the burr where q0 + AK puts it
    # stays within the stream's envelope (0.5 mm) of the planned path, and it moved along the plan
    d = off_plan(plan, [np.radians(kuka.q0 + ak) for _, ak in kuka.aks[::10]])
    assert d.max() < 0.5e-3 + 0.05e-3, d.max()
    moved = np.max(np.abs(kuka.aks[-1][1]))
    assert moved > 0.05, moved
    print(f"RSI: {kuka.answered} of {kuka.sent} answered in time, latency p50 / p99 "
          f"{np.percentile(kuka.latency, 50) * 1e3:.2f} / {np.percentile(kuka.latency, 99) * 1e3:.2f} ms, "
          f"late {kuka.late}, off the plan {d.max() * 1e3:.3f} mm, moved {moved:.3f} deg")
    assert docs and all(d["bridge"] == "rsi" for d in docs)  # its status documents on the wire
    final = json.loads([ln for ln in (tmp_path / "bridge.log").read_text().splitlines() if ln.startswith("{")][-1])
    # the bridge's own late replies (the telegrams queued while it was stopped) and the controller's count
    assert final["late"] >= 10 and late_after <= final["delay"] <= kuka.late, (final, late_after, kuka.late)
    assert "outcome" in err


@pytest.mark.slow
def test_staubli_on_loopback_streams_points_and_an_e_stop_holds_the_feed(plans, tmp_path):
    """A fake VAL3 server behind ``ronaf robot staubli``: the plan's joints (radians) as points 0, 1,
    2, ... each reply awaited; the controller's STATUS saying e-stopped: STOP_TRAJECTORY, and the
    streamer feed-holds naming it."""
    plan = StreamPlan.from_dir(plans / "short")
    ep = f"tcp/127.0.0.1:{free_port()}"
    val3 = FakeVal3(plan.q[0])
    procs, logs, watcher, subs, stream = [], [], None, [], None
    try:
        watcher, subs, status, docs, seen = _cell(tmp_path, plans, ep, procs, logs,
                                                  ["staubli", "127.0.0.1", "--motion-port", val3.motion_port,
                                                   "--state-port", val3.state_port])
        assert wait_for(lambda: seen == {"ft", "robot"}, 30), _logs(tmp_path)
        time.sleep(0.5)  # the streamer's subscriptions have them too
        stream = subprocess.Popen(CLI + ["stream", str(plans / "short"), "--connect", ep, "--timeout", "30"], cwd=ROOT,
                                  env=ENV, stderr=subprocess.PIPE, text=True)
        assert wait_for(lambda: any(s.state == State.RUNNING for s in status), 60), [s.text for s in status] + [_logs(tmp_path)]
        assert until(lambda: len(val3.points) > 100 and status[-1].state == State.RUNNING, status, ep, 30, procs), \
            [s.text for s in status] + [_logs(tmp_path)]
        val3.e_stopped = 1
        assert wait_for(lambda: any(s.reason == Reason.ROBOT_FAULT for s in status), 10), [s.text for s in status]
        assert wait_for(lambda: val3.stops, 5), _logs(tmp_path)
        assert wait_for(lambda: status[-1].state == State.PAUSED, 10), [s.text for s in status]
        n_at_stop = len(val3.points)
        time.sleep(0.5)
        stream.send_signal(signal.SIGINT)
        stream.communicate(timeout=30)
    finally:
        if stream is not None and stream.poll() is None:
            stream.kill()
        end_processes(*procs, timeout=30)
        val3.close()
        for f in logs:
            f.close()
        for s in subs:
            s.undeclare()
        if watcher is not None:
            watcher.close()
    pts = val3.points[:val3.stops[-1]]
    for a, b in zip([0] + val3.stops[:-1], val3.stops):  # each trajectory's sequences 0, 1, 2, ...
        assert [p[0] for p in val3.points[a:b]] == list(range(b - a))
    d = off_plan(plan, [p[1][:6] for p in pts[::10]])
    assert d.max() < 0.5e-3 + 0.05e-3, d.max()  # radians: on the plan, within the stream's envelope (0.5 mm)
    assert all(p[3] > 0 and 0 < p[2] <= 1 for p in pts) and np.all(np.array([p[1][6:] for p in pts]) == 0)
    assert val3.bad == 0 and len(val3.points) == n_at_stop  # nothing sent while e-stopped
    print(f"Staubli: {len(pts)} points before the stop, off the plan {d.max() * 1e3:.3f} mm")
    fault = next(s for s in status if s.reason == Reason.ROBOT_FAULT)
    assert fault.state == State.FEED_HOLD and "e-stopped" in fault.text
    assert any(d["faults"] == "e-stopped, motion not possible" for d in docs), docs[-3:]


def test_a_robot_state_with_undefined_flags_is_refused_on_the_wire():
    ok = encode(RobotState(1, 0.0, np.zeros(6), 1 | 8))
    assert decode(ok).flags == 9
    bad = bytearray(ok)
    bad[16] = 0x10  # the flags field, after the 16-byte header
    with pytest.raises(WireError, match="flags"):
        decode(bytes(bad))
