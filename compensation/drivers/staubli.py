"""Stäubli CS8/CS9 through ROS-Industrial's VAL3 ``ros_server`` (staubli_val3_driver): simple_message
over TCP as pure functions, and the bridge between the streamer (either wire profile) and the
controller (``ronaf robot staubli``; docs/CELL.md says how the controller is set up).

Each message: ``int32`` length of what follows, then ``int32 msg_type, int32 comm_type, int32
reply_code``, then the body; little-endian (``swap``: big-endian, for a controller that swaps).
comm_type 1 topic, 2 request, 3 reply; reply_code 1 success, 2 failure. On the motion port
(11000) JOINT_TRAJ_PT (11) requests: ``int32 sequence, float32 joints[10]`` (radians, six used),
``float32 velocity`` (the fraction of the joints' top speed the segment needs), ``float32 duration``
(s), sequence 0, 1, 2, ... and STOP_TRAJECTORY (sequence -4) to stop; each answered by a reply.
On the state port (11002) the controller publishes JOINT_POSITION (10: ``int32 sequence, float32
joints[10]``) and STATUS (13: seven ``int32``: drives_powered, e_stopped, error_code, in_error,
in_motion, mode, motion_possible; each -1 unknown, 0 off, 1 on).
"""

from __future__ import annotations

import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from ronaf.compensation.drivers.guard import RobotGuard
from ronaf.compensation.drivers.robotlink import fault_names
from ronaf.compensation.service.wire import WireError
from ronaf.models.errors import RonafValueError

MOTION_PORT, STATE_PORT = 11000, 11002
JOINT_POSITION, JOINT_TRAJ_PT, STATUS = 10, 11, 13
TOPIC, REQUEST, REPLY = 1, 2, 3
SUCCESS, FAILURE = 1, 2
STOP_TRAJECTORY = -4
N_JOINTS = 10  # joints in a message; the arm's six first, the rest zero
MAX_MESSAGE = 4096  # bytes after the length field: simple_message's are tens
RECENT = 64  # points sent kept for the queue's estimate
QUEUE_TOL = 1e-6  # rad: points this close to the nearest to where the arm is count as reached
STANDING = 1e-9  # rad: a setpoint this close to the last point sent is not sent again
QUEUE_STATE_S = 0.05  # s: a joint position older than this does not bound the queue


def _order(swap: bool) -> str:
    return ">" if swap else "<"


def pack(msg_type: int, comm_type: int, reply_code: int, body: bytes, swap: bool = False) -> bytes:
    """One simple_message: the length prefix, the header and ``body``."""
    o = _order(swap)
    return struct.pack(f"{o}iiii", 12 + len(body), msg_type, comm_type, reply_code) + body


def joints10(q: np.ndarray) -> list[float]:
    """The arm's joints (rad) as a message's ten."""
    q = np.asarray(q, float)
    if q.shape[0] > N_JOINTS or not np.all(np.isfinite(q)):
        raise RonafValueError(f"joints {q}: at most {N_JOINTS} finite values")
    return q.tolist() + [0.0] * (N_JOINTS - q.shape[0])


def trajectory_point(seq: int, q: np.ndarray, velocity: float, duration: float, swap: bool = False) -> bytes:
    """A JOINT_TRAJ_PT request: point ``seq`` at joints ``q`` (rad), ``velocity`` (fraction of the top
    speed, 0-1), reached after ``duration`` s."""
    body = struct.pack(f"{_order(swap)}i10fff", seq, *joints10(q), velocity, duration)
    return pack(JOINT_TRAJ_PT, REQUEST, 0, body, swap)


def stop_trajectory(swap: bool = False) -> bytes:
    """STOP_TRAJECTORY: a JOINT_TRAJ_PT request of sequence -4."""
    return trajectory_point(STOP_TRAJECTORY, np.zeros(N_JOINTS), 0.0, 0.0, swap)


@dataclass(frozen=True)
class Message:
    msg_type: int
    comm_type: int
    reply_code: int
    body: bytes


class MessageReader:
    """Splits a TCP byte stream into messages (``feed`` bytes, ``messages`` out); WireError on a
    length no simple_message has."""

    def __init__(self, swap: bool = False) -> None:
        self.swap, self.buf = swap, bytearray()

    def feed(self, data: bytes) -> list[Message]:
        self.buf += data
        out, o = [], _order(self.swap)
        while len(self.buf) >= 4:
            (n,) = struct.unpack_from(f"{o}i", self.buf)
            if not 12 <= n <= MAX_MESSAGE:
                raise WireError("size", f"simple_message of length {n} (12-{MAX_MESSAGE}): not the VAL3 server's, or "
                                        "its byte order is the other (--byte-swap)")
            if len(self.buf) < 4 + n:
                break
            t, c, r = struct.unpack_from(f"{o}iii", self.buf, 4)
            out.append(Message(t, c, r, bytes(self.buf[16:4 + n])))
            del self.buf[:4 + n]
        return out


def joint_position(m: Message, swap: bool = False) -> tuple[int, np.ndarray]:
    """(sequence, the six joints in rad) of a JOINT_POSITION."""
    if m.msg_type != JOINT_POSITION or len(m.body) != 44:
        raise WireError("type", f"JOINT_POSITION of {len(m.body)} bytes (44 expected)")
    v = struct.unpack(f"{_order(swap)}i10f", m.body)
    q = np.array(v[1:7], float)
    if not np.all(np.isfinite(q)):
        raise WireError("nonfinite", "JOINT_POSITION: NaN or inf")
    return v[0], q


@dataclass(frozen=True)
class RobotStatus:
    """The controller's STATUS (TriStates: -1 unknown, 0 off, 1 on; error_code the controller's)."""

    drives_powered: int
    e_stopped: int
    error_code: int
    in_error: int
    in_motion: int
    mode: int
    motion_possible: int

    @property
    def flags(self) -> int:
        """The faults as a robot state's flags (messages.ROBOT_FAULTS); an unknown TriState is none."""
        return (1 if self.e_stopped == 1 else 0) | (2 if self.in_error == 1 else 0) | \
            (4 if self.motion_possible == 0 else 0) | (8 if self.drives_powered == 0 else 0)


def robot_status(m: Message, swap: bool = False) -> RobotStatus:
    if m.msg_type != STATUS or len(m.body) != 28:
        raise WireError("type", f"STATUS of {len(m.body)} bytes (28 expected)")
    return RobotStatus(*struct.unpack(f"{_order(swap)}7i", m.body))


def connect(host: str, port: int, what: str, timeout: float = 5.0) -> socket.socket:
    """A TCP connection to the VAL3 server's ``what`` port, Nagle off; a clear error if refused."""
    try:
        s = socket.create_connection((host, port), timeout=timeout)
    except OSError as e:
        raise ConnectionError(f"cannot connect to the VAL3 server's {what} port {host}:{port}: "
                              f"{e.strerror or e} (is ros_server running on the controller?)") from None
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


class StaubliBridge:
    """Streams the setpoints in ``inbox`` (robotlink.SetpointInbox) to the VAL3 server at ``host`` as
    trajectory points, each reply awaited, and publishes its joint positions and faults through
    ``out`` (robotlink.RobotOut). Holds (STOP_TRAJECTORY) when no setpoint came for ``hold_s``,
    when the controller reports a fault (e-stopped, in error, motion not possible, drives off), when
    a reply fails or does not come within ``reply_timeout`` s, or a setpoint jumps more than
    ``max_step_deg`` on a joint; then follows again only on a new start (``RobotGuard``). Keeps at
    most ``max_queue`` points ahead of where the controller reports the arm: beyond, the newest
    setpoint waits and goes with the skipped time as its duration."""

    def __init__(self, host: str, inbox, out, motion_port: int = MOTION_PORT, state_port: int = STATE_PORT,
                 swap: bool = False, dt: float = 0.004, hold_s: float = 0.012, max_step_deg: float = 0.5,
                 max_queue: int = 3, reply_timeout: float = 0.5, v_max: np.ndarray | None = None, log=None) -> None:
        if not (max_step_deg > 0 and max_queue >= 1 and dt > 0 and hold_s > 0):
            raise RonafValueError("max step, queue, dt and hold time must be positive")
        self.host, self.ports, self.swap = host, (motion_port, state_port), swap
        self.inbox, self.out = inbox, out
        self.dt, self.hold_s, self.max_step = dt, hold_s, np.radians(max_step_deg)
        self.max_queue, self.reply_timeout = int(max_queue), reply_timeout
        self.v_max = np.asarray(v_max, float) if v_max is not None else None
        self.log = log or (lambda text: print(f"ronaf robot staubli: {text}", file=sys.stderr, flush=True))
        self.guard = RobotGuard(dt=hold_s, hold_cycles=1)
        self.stats = StaubliStats()
        self.q_meas: np.ndarray | None = None
        self._t_meas = -np.inf  # monotonic time of q_meas
        self.status_msg: RobotStatus | None = None
        self.flags = 0
        self.seq = 0  # the next point's sequence number in this trajectory
        self.q_sent: np.ndarray | None = None
        self._recent: deque = deque(maxlen=RECENT)  # the joints of the last points sent, as sent (float32)
        self._received_at_send = 0  # the inbox's count of setpoints when the last point was sent
        self.motion = self.state = None
        self._motion_reader = MessageReader(swap)
        self._said_jump = False
        self._lock = threading.Lock()

    # --- state port
    def on_state_message(self, m: Message) -> None:
        """A JOINT_POSITION or STATUS from the state port: published as the robot's state."""
        if m.msg_type == JOINT_POSITION:
            _, q = joint_position(m, self.swap)
            with self._lock:
                self.q_meas, self._t_meas = q, time.monotonic()
            self.out.state(q, self.flags)
        elif m.msg_type == STATUS:
            st = robot_status(m, self.swap)
            with self._lock:
                changed, self.status_msg, self.flags = st.flags != self.flags, st, st.flags
            if changed:
                self.log(f"controller: {fault_names(st.flags) or 'no fault'} (error code {st.error_code})")
                if self.q_meas is not None:
                    self.out.state(self.q_meas, self.flags)

    def read_state(self, stop) -> None:
        """The state port's messages until ``stop`` (a thread of its own; reconnects once a second)."""
        reader = MessageReader(self.swap)
        while not stop.is_set():
            if self.state is None:
                try:
                    self.state = connect(self.host, self.ports[1], "state")
                    self.state.settimeout(0.2)
                    reader = MessageReader(self.swap)
                except ConnectionError as e:
                    self.log(str(e))
                    stop.wait(1.0)
                    continue
            try:
                data = self.state.recv(4096)
                if not data:
                    raise ConnectionError("the state port closed")
                for m in reader.feed(data):
                    self.on_state_message(m)
            except TimeoutError:
                continue
            except (OSError, WireError) as e:
                self.log(f"state port: {e}; reconnecting")
                self.stats.state_lost += 1
                self.state.close()
                self.state = None

    # --- motion port
    def _request(self, data: bytes, timeout: float) -> int:
        """Send a request and wait for its reply: the reply code (0: none came in time)."""
        self.motion.sendall(data)
        t_end = time.monotonic() + timeout
        while (rest := t_end - time.monotonic()) > 0:
            self.motion.settimeout(rest)
            try:
                chunk = self.motion.recv(4096)
            except TimeoutError:
                break
            if not chunk:
                raise ConnectionError("the motion port closed")
            for m in self._motion_reader.feed(chunk):
                if m.msg_type == JOINT_TRAJ_PT and m.comm_type == REPLY:
                    return m.reply_code
        return 0

    def stop_motion(self, why: str) -> None:
        """STOP_TRAJECTORY (reply awaited), the trajectory's sequence back to 0; said with ``why``."""
        self.stats.stops += 1
        self.seq, self.q_sent = 0, None
        self._recent.clear()
        self.log(f"STOP_TRAJECTORY: {why}")
        self.out.status(self.status("holding", why))
        if self.motion is None:
            return
        try:
            if self._request(stop_trajectory(self.swap), min(self.reply_timeout, 0.2)) != SUCCESS:
                self.log("STOP_TRAJECTORY not confirmed by the controller")
        except OSError as e:
            self.log(f"STOP_TRAJECTORY not sent: {e}")
            self._drop_motion()

    def _drop_motion(self) -> None:
        if self.motion is not None:
            self.motion.close()
        self.motion = None
        self._motion_reader = MessageReader(self.swap)

    def queue(self) -> int:
        """Points sent ahead of the one nearest where the controller last reported the arm (the latest
        of those within QUEUE_TOL of the nearest: a path standing still is no queue); 0 when that
        report is older than QUEUE_STATE_S (the estimate would be stale)."""
        with self._lock:
            q, t = self.q_meas, self._t_meas
        if q is None or not self._recent or time.monotonic() - t > QUEUE_STATE_S:
            return 0
        d = np.abs(np.array(self._recent) - q).max(axis=1)
        nearest = int(np.nonzero(d <= d.min() + QUEUE_TOL)[0][-1])
        return len(self._recent) - 1 - nearest

    def send_point(self, q: np.ndarray) -> bool:
        """One trajectory point to ``q`` (rad), its reply awaited; its duration the setpoints' time since
        the last point sent (a setpoint that waited for a full queue or a slow reply is merged into
        the next). False when it failed (then held)."""
        if self.queue() >= self.max_queue:
            self.stats.coalesced += 1
            return True
        n = max(1, self.inbox.received - self._received_at_send) if self.q_sent is not None else 1
        duration = self.dt * n
        step = np.abs(q - self.q_sent) if self.q_sent is not None else np.zeros_like(q)
        v = float(np.clip(np.max(step / duration / self.v_max), 1e-3, 1.0)) if self.v_max is not None else 1.0
        try:
            code = self._request(trajectory_point(self.seq, q, v, duration, self.swap), self.reply_timeout)
        except OSError as e:
            self._drop_motion()
            self.stats.failed += 1
            self._hold(f"motion port: {e}")
            return False
        if code != SUCCESS:
            self.stats.failed += 1
            self._hold(f"point {self.seq} {'refused by the controller' if code else 'not answered'} "
                       f"({'reply code ' + str(code) if code else f'no reply in {self.reply_timeout * 1e3:.0f} ms'})")
            return False
        self.stats.points += 1
        self._recent.append(np.asarray(q, np.float32).astype(float))
        self.seq, self.q_sent, self._received_at_send = self.seq + 1, q.copy(), self.inbox.received
        return True

    def _hold(self, why: str) -> None:
        with self._lock:
            here = self.q_meas if self.q_meas is not None else self.q_sent  # where the arm stops
        if here is not None:
            self.guard.hold_here(here, why)
        self.stats.holds += 1
        self.stop_motion(why)

    def cycle(self, q_new: np.ndarray | None, at_rest: bool | None) -> None:
        """One setpoint (None: none came within the hold time): checked, then sent or held."""
        if self.flags:
            if self.guard.armed:
                self._hold(f"the controller reports {fault_names(self.flags)}")
            return
        with self._lock:
            here = self.q_sent if self.q_sent is not None else self.q_meas
        if here is None:  # the arm's joints not known yet: nothing is sent
            return
        if q_new is not None and np.max(np.abs(q_new - here)) > self.max_step:
            step = float(np.degrees(np.max(np.abs(q_new - here))))
            self.stats.jumps += 1
            why = f"setpoint {step:.3f} deg from the last point (more than --max-step-deg {np.degrees(self.max_step):g}): refused"
            if self.guard.armed:
                self._hold(why)
            elif not self._said_jump:
                self.log(why + "; is the robot at the plan's first setpoint?")
            self._said_jump = True
            return
        self._said_jump = self._said_jump and q_new is None
        q_cmd, ev = self.guard.step(q_new, at_rest, here)
        if ev is not None:
            if ev.kind == "hold":
                self.stats.holds += 1
                self.stop_motion(ev.text)
            else:
                self.log(f"{ev.kind}: {ev.text}")
        if q_new is not None and q_cmd is q_new:
            if self.q_sent is not None and np.max(np.abs(q_new - self.q_sent)) < STANDING:
                self._received_at_send = self.inbox.received  # the arm stands there: nothing to send, no duration
                return
            if self.motion is None:
                self._hold("no connection to the motion port")
                return
            self.send_point(q_new)

    def run(self, stop, status_period: float = 1.0) -> "StaubliStats":
        """Connect, then stream until ``stop``; STOP_TRAJECTORY on the way out."""
        reader = threading.Thread(target=self.read_state, args=(stop,), daemon=True, name="ronaf-staubli-state")
        reader.start()
        t_status, t_retry = time.monotonic() + status_period, 0.0
        try:
            while not stop.is_set():
                if self.motion is None and time.monotonic() >= t_retry:
                    t_retry = time.monotonic() + 1.0
                    try:
                        self.motion = connect(self.host, self.ports[0], "motion")
                        self.log(f"motion port {self.host}:{self.ports[0]} connected")
                    except ConnectionError as e:
                        self.log(str(e))
                got = self.inbox.wait(self.hold_s)
                q_new, at_rest = self.inbox.take() if got else (None, None)
                self.cycle(q_new, at_rest)
                if time.monotonic() >= t_status:
                    t_status = time.monotonic() + status_period
                    self.out.status(self.status("following" if self.guard.armed else "holding"))
        finally:
            if self.guard.armed:
                self.stop_motion("the bridge is ending")
            reader.join(timeout=1.0)
            for s in (self.motion, self.state):
                if s is not None:
                    s.close()
            self.out.status(self.status("stopped"))
        return self.stats

    def status(self, state: str, text: str = "") -> dict:
        """The bridge's status document (robotlink.RobotOut.status)."""
        return {"bridge": "staubli", "state": state, "text": text, "controller": f"{self.host}:{self.ports[0]}",
                "faults": fault_names(self.flags), "sequence": self.seq, "queue": self.queue(), **asdict(self.stats)}


@dataclass
class StaubliStats:
    """Points sent (each confirmed), points merged into the next while the queue was full, failed
    requests (refused, unanswered, connection lost), STOP_TRAJECTORY sent, holds, setpoints refused
    as a jump, state-port connections lost."""

    points: int = 0
    coalesced: int = 0
    failed: int = 0
    stops: int = 0
    holds: int = 0
    jumps: int = 0
    state_lost: int = 0

