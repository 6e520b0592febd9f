"""The simulated cell behind a real robot controller's interface, so that the bridges (``ronaf robot
rsi``, ``ronaf robot staubli``) and everything before them run as on the arm
(``ronaf dry-run --realtime --robot rsi|staubli``): a KUKA RSI controller (telegrams over UDP every
period, the axes following AK) and Staubli's VAL3 ros_server (simple_message over TCP: trajectory
points queued and executed at their durations, joint positions and status published). Each steps
the cell (``SimNode.tick``: the arm, its F/T and tracker onto the wire) once per period on its own
clock, as a controller's interpolation cycle does; the robot's state reaches the streamer through
the bridge."""

from __future__ import annotations

import re
import socket
import struct
import threading
import time
from collections import deque

import numpy as np

from ronaf.compensation.drivers.staubli import (
    JOINT_POSITION,
    JOINT_TRAJ_PT,
    REPLY,
    REQUEST,
    STATUS,
    STOP_TRAJECTORY,
    SUCCESS,
    MessageReader,
    pack,
)
from ronaf.compensation.service.wire import WireError

_AK = re.compile(rb'(A[1-6])="([-+0-9.eE]+)"')
_IPOC = re.compile(rb"<IPOC>(\d+)</IPOC>")


def _periods(stop: threading.Event, dt: float):
    """Yield once per period of ``dt`` s until ``stop`` (behind by more than a period: from now on)."""
    t_next = time.perf_counter()
    while not stop.is_set():
        yield
        t_next += dt
        rest = t_next - time.perf_counter()
        if rest < -dt:
            t_next = time.perf_counter()
        elif rest > 0:
            time.sleep(rest)


def _accepted(server: socket.socket, stop: threading.Event):
    """Yield each connection ``server`` accepts until ``stop`` (checked every 0.2 s)."""
    server.settimeout(0.2)
    while not stop.is_set():
        try:
            conn, _ = server.accept()
        except TimeoutError:
            continue
        yield conn


class SimRsiController:
    """A KUKA controller running RSI with the simulated cell as its arm: every period a telegram to
    ``target`` (the bridge's UDP port) with AIPos (the cell's joints measured), ASPos (commanded),
    Delay (late replies so far) and IPOC; the reply awaited until the period ends; the arm commanded
    to the axes at the first telegram plus the reply's AK (the last AK where no reply came in time,
    counted late)."""

    def __init__(self, node, target: tuple[str, int]) -> None:
        self.node, self.target, self.dt = node, target, node.sim.dt
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.q0 = np.degrees(np.asarray(node.sim.servo.q, float))
        self.ak = np.zeros(6)
        self.ipoc, self.late, self.answered = 0, 0, 0

    def _telegram(self) -> bytes:
        q = np.degrees(np.asarray(self.node.sim.servo.q, float))
        a = " ".join(f'A{i + 1}="{v:.6f}"' for i, v in enumerate(q))
        s = " ".join(f'A{i + 1}="{v:.6f}"' for i, v in enumerate(self.q0 + self.ak))
        return f'<Rob Type="KUKA"><AIPos {a}/><ASPos {s}/><Delay D="{self.late}"/><IPOC>{self.ipoc}</IPOC></Rob>'.encode()

    def run(self, stop: threading.Event) -> None:
        for _ in _periods(stop, self.dt):
            self.ipoc += int(round(self.dt * 1e3))
            t_end = time.perf_counter() + self.dt * 0.9
            self.sock.sendto(self._telegram(), self.target)
            got = False
            while not got and (rest := t_end - time.perf_counter()) > 0:
                self.sock.settimeout(rest)
                try:
                    data = self.sock.recv(4096)
                except (TimeoutError, OSError):
                    break
                m = _IPOC.search(data)
                vals = dict(_AK.findall(data))
                if m and int(m.group(1)) == self.ipoc and len(vals) == 6:
                    self.ak = np.array([float(vals[f"A{i}".encode()]) for i in range(1, 7)])
                    got = True
            self.late += not got
            self.answered += got
            self.node.command(np.radians(self.q0 + self.ak))
            self.node.tick()

    def close(self) -> None:
        self.sock.close()


class SimVal3Server:
    """Staubli's VAL3 ros_server with the simulated cell as its arm: the motion port (a TCP server)
    takes JOINT_TRAJ_PT requests, answers each, queues its points and executes them at their
    durations (STOP_TRAJECTORY empties the queue); the state port publishes JOINT_POSITION every
    period and STATUS every tenth. ``motion_port``/``state_port``: where it listens (loopback)."""

    def __init__(self, node) -> None:
        self.node, self.dt = node, node.sim.dt
        self.servers = [socket.create_server(("127.0.0.1", 0)) for _ in range(2)]
        self.motion_port, self.state_port = (s.getsockname()[1] for s in self.servers)
        self.queue: deque = deque()  # (joints, periods left)
        self.q_cmd = np.asarray(node.sim.servo.q, float).copy()
        self.lock = threading.Lock()
        self.state_conn: socket.socket | None = None
        self.points = self.stops = 0

    def _serve_motion(self, stop: threading.Event) -> None:
        for conn in _accepted(self.servers[0], stop):
            conn.settimeout(0.2)
            reader = MessageReader()
            with conn:
                while not stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    try:
                        msgs = reader.feed(data)
                    except WireError:
                        break
                    for m in msgs:
                        if m.msg_type == JOINT_TRAJ_PT and m.comm_type == REQUEST and len(m.body) == 52:
                            self._take(struct.unpack("<i10fff", m.body))
                            conn.sendall(pack(JOINT_TRAJ_PT, REPLY, SUCCESS, m.body))

    def _take(self, v: tuple) -> None:
        with self.lock:
            if v[0] == STOP_TRAJECTORY:
                self.queue.clear()
                self.stops += 1
            else:
                self.queue.append((np.array(v[1:7], float), max(1, int(round(v[12] / self.dt)))))
                self.points += 1

    def _serve_state(self, stop: threading.Event) -> None:
        for conn in _accepted(self.servers[1], stop):
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.state_conn = conn
            while not stop.is_set() and self.state_conn is conn:
                stop.wait(0.2)

    def _publish_state(self, k: int) -> None:
        conn = self.state_conn
        if conn is None:
            return
        q = np.asarray(self.node.sim.servo.q, float)
        try:
            conn.sendall(pack(JOINT_POSITION, 1, 0, struct.pack("<i10f", k, *q, 0.0, 0.0, 0.0, 0.0)))
            if k % 10 == 0:
                conn.sendall(pack(STATUS, 1, 0, struct.pack("<7i", 1, 0, 0, 0, int(bool(self.queue)), 2, 1)))
        except OSError:
            self.state_conn = None
            conn.close()

    def run(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=f, args=(stop,), daemon=True) for f in (self._serve_motion, self._serve_state)]
        for th in threads:
            th.start()
        for k, _ in enumerate(_periods(stop, self.dt)):
            with self.lock:
                if self.queue:  # the head point, reached linearly over its periods
                    q, n = self.queue[0]
                    self.q_cmd = self.q_cmd + (q - self.q_cmd) / n
                    if n <= 1:
                        self.queue.popleft()
                    else:
                        self.queue[0] = (q, n - 1)
            self.node.command(self.q_cmd)
            self.node.tick()
            self._publish_state(k)
        for th in threads:
            th.join(timeout=1.0)

    def close(self) -> None:
        for s in self.servers:
            s.close()
        if self.state_conn is not None:
            self.state_conn.close()
