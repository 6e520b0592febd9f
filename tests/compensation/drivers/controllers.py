"""Fake robot controllers on loopback, written here from the protocols' published layouts (the KUKA
RSI telegram and reply, ROS-Industrial's simple_message as the VAL3 ros_server speaks it), never
from the bridges' code."""

import re
import socket
import struct
import threading
import time

import numpy as np

_AK = re.compile(rb'<AK\s+([^>]*?)/?>')
_ATTR = re.compile(rb'(A[1-6])="([^"]*)"')
_IPOC = re.compile(rb"<IPOC>\s*(\d+)\s*</IPOC>")


class FakeKuka:
    """An RSI ETHERNET object: a telegram every ``cycle`` s to ``target`` (RIst, AIPos, ASPos, Delay,
    IPOC; elements in the order RSI's default configuration sends them, with a Tech element
    besides). The axes are commanded at ``q0_deg`` + AK (absolute correction) and measured one cycle
    later. A reply counts when it comes before the next telegram and echoes its IPOC; one that does
    not is late (the ``Delay`` count of the following telegrams)."""

    def __init__(self, target, q0_deg, cycle=0.004):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.target, self.cycle = target, cycle
        self.q0 = np.asarray(q0_deg, float)
        self.ak = np.zeros(6)
        self.aipos = self.q0.copy()
        self.ipoc = 1_000_000
        self.sent = self.answered = self.late = self.wrong_ipoc = 0
        self.latency: list[float] = []  # s, telegram sent to its reply received
        self.aks: list[tuple[int, np.ndarray]] = []  # (ipoc, AK) of each reply in time
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def telegram(self) -> bytes:
        a = " ".join(f'A{i + 1}="{v:.4f}"' for i, v in enumerate(self.aipos))
        s = " ".join(f'A{i + 1}="{v:.4f}"' for i, v in enumerate(self.q0 + self.ak))
        return (f'<Rob Type="KUKA"><RIst X="445.0" Y="0.0" Z="890.0" A="0.0" B="90.0" C="0.0"/>'
                f'<RSol X="445.0" Y="0.0" Z="890.0" A="0.0" B="90.0" C="0.0"/><AIPos {a}/><ASPos {s}/>'
                f'<Tech C11="0" C12="0"/><Delay D="{self.late}"/><IPOC>{self.ipoc}</IPOC></Rob>').encode()

    def _run(self):
        t_next = time.perf_counter()
        while not self.stop.is_set():
            self.ipoc += int(self.cycle * 1000)
            self.aipos = self.q0 + self.ak  # where the last cycle's command took the axes
            t_sent = time.perf_counter()
            self.sock.sendto(self.telegram(), self.target)
            self.sent += 1
            t_next += self.cycle
            if t_next < t_sent:  # this thread fell behind (a busy machine): the next cycle from now
                t_next = t_sent + self.cycle
            got = False
            while (rest := t_next - time.perf_counter()) > 0:
                self.sock.settimeout(rest)
                try:
                    data = self.sock.recv(4096)
                except (TimeoutError, OSError):
                    break
                m = _IPOC.search(data)
                if m is None or int(m.group(1)) != self.ipoc:
                    self.wrong_ipoc += m is None or int(m.group(1)) > self.ipoc  # an old telegram's is late, not wrong
                    continue
                ak = _AK.search(data)
                vals = dict(_ATTR.findall(ak.group(1))) if ak else {}
                self.ak = np.array([float(vals[f"A{i}".encode()]) for i in range(1, 7)])
                self.aks.append((self.ipoc, self.ak.copy()))
                self.latency.append(time.perf_counter() - t_sent)
                self.answered += 1
                got = True
            if not got:
                self.late += 1
            while (rest := t_next - time.perf_counter()) > 0:
                time.sleep(rest)

    def close(self):
        self.stop.set()
        self.th.join(timeout=2)
        self.sock.close()


# simple_message as the VAL3 ros_server speaks it: int32 length, int32 msg_type, comm_type,
# reply_code, body; little-endian
JOINT_POSITION, JOINT_TRAJ_PT, STATUS = 10, 11, 13


def _message(msg_type, comm_type, reply_code, body):
    return struct.pack("<iiii", 12 + len(body), msg_type, comm_type, reply_code) + body


def _read(conn, n):
    buf = b""
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise ConnectionError
        buf += chunk
    return buf


class FakeVal3:
    """The VAL3 ros_server: a motion port answering each JOINT_TRAJ_PT request (comm_type 2) with a
    reply (comm_type 3, reply_code 1) after ``reply_delay`` s, and a state port publishing
    JOINT_POSITION at 100 Hz and STATUS at 10 Hz. The arm reaches each point as it is accepted;
    STOP_TRAJECTORY (sequence -4) is noted. ``e_stopped`` sets STATUS's e_stopped."""

    def __init__(self, q0, reply_delay=0.0005):
        self.motion = socket.create_server(("127.0.0.1", 0))
        self.state = socket.create_server(("127.0.0.1", 0))
        self.motion_port, self.state_port = self.motion.getsockname()[1], self.state.getsockname()[1]
        self.q = np.asarray(q0, float).copy()
        self.reply_delay = reply_delay
        self.points: list[tuple[int, np.ndarray, float, float]] = []  # sequence, joints (rad), velocity, duration
        self.stops: list[int] = []  # index into points at each STOP_TRAJECTORY
        self.bad = 0  # requests that were not well-formed JOINT_TRAJ_PT requests
        self.e_stopped = 0
        self.stop = threading.Event()
        self.ths = [threading.Thread(target=f, daemon=True) for f in (self._motion, self._state)]
        for th in self.ths:
            th.start()

    def _motion(self):
        self.motion.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.motion.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.2)
            with conn:
                while not self.stop.is_set():
                    try:
                        (n,) = struct.unpack("<i", _read(conn, 4))
                        t, c, r = struct.unpack("<iii", _read(conn, 12))
                        body = _read(conn, n - 12)
                    except TimeoutError:
                        continue
                    except (ConnectionError, OSError):
                        break
                    if t != JOINT_TRAJ_PT or c != 2 or len(body) != 52:
                        self.bad += 1
                        continue
                    v = struct.unpack("<i10fff", body)
                    seq, joints, vel, dur = v[0], np.array(v[1:11]), v[11], v[12]
                    if seq == -4:
                        self.stops.append(len(self.points))
                    else:
                        self.points.append((seq, joints, vel, dur))
                        self.q = joints[:6].astype(float)
                    time.sleep(self.reply_delay)
                    conn.sendall(_message(JOINT_TRAJ_PT, 3, 1, body))

    def _state(self):
        self.state.settimeout(0.2)
        while not self.stop.is_set():
            try:
                conn, _ = self.state.accept()
            except TimeoutError:
                continue
            with conn:
                k = 0
                while not self.stop.wait(0.01):
                    try:
                        conn.sendall(_message(JOINT_POSITION, 1, 0, struct.pack("<i10f", k, *self.q, *[0.0] * 4)))
                        if k % 10 == 0:
                            st = (1, self.e_stopped, 0, 0, 1, 2, 0 if self.e_stopped else 1)
                            conn.sendall(_message(STATUS, 1, 0, struct.pack("<7i", *st)))
                    except OSError:
                        break
                    k += 1

    def close(self):
        self.stop.set()
        for th in self.ths:
            th.join(timeout=2)
        self.motion.close()
        self.state.close()
