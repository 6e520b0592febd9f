"""KUKA RSI (RobotSensorInterface) over UDP: the telegram layout as pure functions, and the bridge
between the streamer (either wire profile) and the controller's RSI ETHERNET object
(``ronaf robot rsi``; docs/CELL.md says how the controller is set up).

Every RSI cycle (4 ms; 12 ms on older systems) the controller sends a telegram, XML, e.g.
``<Rob Type="KUKA"><RIst X=".." .. C=".."/><AIPos A1=".." .. A6=".."/><ASPos A1=".." .. A6=".."/>
<Delay D=".."/><IPOC>123645634563</IPOC></Rob>`` (millimetres and degrees; other elements may be
present, in any order), and expects the answer ``<Sen Type="SENTYPE"><AK A1=".." .. A6=".."/>
<IPOC>same</IPOC></Sen>`` before its next cycle. ``AK`` is the absolute axis correction (degrees)
from where the axes were commanded at the first telegram (``ASPos`` then): AK = q_setpoint - q_start.
``AIPos`` (the axes measured) goes onto the wire as the robot's state; ``Delay`` is the controller's
count of late replies.
"""

from __future__ import annotations

import math
import re
import socket
import struct
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ronaf.compensation.drivers.guard import HOLD_CYCLES, GuardEvent, RobotGuard
from ronaf.compensation.service.wire import WireError
from ronaf.models.errors import RonafValueError

RSI_PORT = 49152
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")
MAX_TELEGRAM = 8192  # bytes: an RSI telegram is a few hundred
NEW_SESSION_S = 0.5  # s without telegrams: the next one starts a new RSI session (RSI_ON again)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: the kernel's arrival time of each datagram


@dataclass(frozen=True)
class Telegram:
    """One controller telegram: ``ipoc`` (its cycle's stamp, echoed), the axes measured and commanded
    (degrees, A1..A6; None where absent) and the controller's late-reply count (None: absent)."""

    ipoc: int
    aipos: np.ndarray | None
    aspos: np.ndarray | None
    delay: int | None


_ROOT = re.compile(rb"\s*(?:<\?xml[^>]*\?>\s*)?<(\w+)")
_ELEMENT = re.compile(rb"<(AIPos|ASPos|Delay)\b([^>]*)>")
_ATTR = re.compile(rb"""(\w+)\s*=\s*(?:"([^"]*)"|'([^']*)')""")
_IPOC = re.compile(rb"<IPOC>\s*(\d+)\s*</IPOC>")


def _attributes(text: bytes) -> dict[str, str]:
    return {k.decode(): (a or b).decode() for k, a, b in _ATTR.findall(text)}


def _axes(attrs: dict[str, str] | None, tag: str) -> np.ndarray | None:
    if attrs is None:
        return None
    try:
        v = np.array([float(attrs[a]) for a in AXES])
    except (KeyError, ValueError):
        raise WireError("type", f"RSI telegram: <{tag}> without six numbers A1..A6") from None
    if not np.all(np.isfinite(v)):
        raise WireError("nonfinite", f"RSI telegram: NaN or inf in <{tag}>")
    return v


def parse_telegram(data: bytes) -> Telegram:
    """The telegram in ``data``; WireError naming what is wrong (not a whole <Rob> element, no IPOC,
    an axis element without its six numbers). Read by pattern, not by an XML parser: a telegram
    is one flat element of a known layout, and this takes a few microseconds where a parser takes
    thirty, inside the controller's cycle."""
    if len(data) > MAX_TELEGRAM:
        raise WireError("size", f"RSI telegram of {len(data)} bytes (at most {MAX_TELEGRAM})")
    root = _ROOT.match(data)
    if root is None:
        raise WireError("type", "RSI telegram: not XML (no opening element)")
    if root.group(1) != b"Rob":
        raise WireError("type", f"RSI telegram: root element <{root.group(1).decode(errors='replace')}>, <Rob> expected")
    if not data.rstrip().endswith(b"</Rob>"):
        raise WireError("type", "RSI telegram: not XML (no closing </Rob>: cut short?)")
    ipoc = _IPOC.search(data)
    if ipoc is None:
        raise WireError("type", "RSI telegram: no <IPOC> number")
    found = {m.group(1).decode(): _attributes(m.group(2)) for m in _ELEMENT.finditer(data)}
    delay = found.get("Delay")
    try:
        d = int(delay["D"]) if delay is not None else None
    except (KeyError, ValueError):
        raise WireError("type", "RSI telegram: <Delay> without a count D") from None
    return Telegram(int(ipoc.group(1)), _axes(found.get("AIPos"), "AIPos"), _axes(found.get("ASPos"), "ASPos"), d)


def reply(ipoc: int, ak_deg: np.ndarray, sentype: str = "ronaf") -> bytes:
    """The answer to the telegram of ``ipoc``: the axis correction ``ak_deg`` (degrees, A1..A6)."""
    ak = " ".join(f'{a}="{v:.6f}"' for a, v in zip(AXES, np.asarray(ak_deg, float).tolist()))
    return f'<Sen Type="{sentype}"><AK {ak} /><IPOC>{int(ipoc)}</IPOC></Sen>'.encode()


@dataclass
class RsiStats:
    """What the bridge counted: telegrams, replies, bad telegrams (no reply possible), replies sent
    later than ``late_ms`` after their telegram arrived (``late``; the slowest in ``reply_max_ms``),
    the controller's own count of late replies (``delay``, its Delay element), holds (the streamer
    stopped, or a step refused), setpoints refused (a late one, or a step beyond --max-step-deg:
    ``jumps``), gaps between telegrams of more than 1.5 cycles, RSI sessions (a new start after
    NEW_SESSION_S without telegrams)."""

    telegrams: int = 0
    replies: int = 0
    bad: int = 0
    late: int = 0
    reply_max_ms: float = 0.0
    delay: int = 0
    holds: int = 0
    refused: int = 0
    jumps: int = 0
    gaps: int = 0
    sessions: int = 0
    setpoints: int = 0
    rejected: dict = field(default_factory=dict)


class RsiBridge:
    """Answers the RSI telegrams arriving on ``sock`` (a bound UDP socket) with the axis correction of
    the newest setpoint in ``inbox`` (robotlink.SetpointInbox), publishes each telegram's AIPos as
    the robot's state through ``out`` (robotlink.RobotOut). Holds (the last AK) within
    ``hold_cycles`` telegrams without a setpoint and follows again only on a new start (``RobotGuard``);
    refuses a setpoint whose AK differs from the last by more than ``max_step_deg`` on any axis."""

    def __init__(self, sock: socket.socket, inbox, out, sentype: str = "ronaf", max_step_deg: float = 0.5,
                 hold_cycles: int = HOLD_CYCLES, late_ms: float = 2.0, cycle_s: float = 0.004, log=None) -> None:
        if not (math.isfinite(max_step_deg) and max_step_deg > 0):
            raise RonafValueError(f"--max-step-deg must be a positive number of degrees, got {max_step_deg}")
        if not (cycle_s > 0 and late_ms > 0 and hold_cycles >= 1):
            raise RonafValueError(f"the RSI cycle ({cycle_s * 1e3:g} ms), --late-ms ({late_ms:g}) and --hold-cycles "
                                  f"({hold_cycles}) must be positive")
        if not sentype or any(c in sentype for c in "<>&\"' "):
            raise RonafValueError(f"--sentype {sentype!r}: the SENTYPE of the RSI configuration, a plain word")
        self.sock, self.inbox, self.out = sock, inbox, out
        self.sentype, self.max_step, self.hold_cycles = sentype, float(max_step_deg), int(hold_cycles)
        self.late_s, self.cycle_s = late_ms * 1e-3, float(cycle_s)
        self.log = log or (lambda text: print(f"ronaf robot rsi: {text}", file=sys.stderr, flush=True))
        self.stats = RsiStats()
        self.q0: np.ndarray | None = None  # deg: the axes commanded at the session's first telegram
        self.ak = np.zeros(6)  # deg: the correction answered last
        self.guard = RobotGuard(dt=cycle_s, hold_cycles=hold_cycles)
        self.controller: tuple[str, int] | None = None
        self._t_last: float | None = None  # monotonic time of the last telegram
        self._said_jump = False
        self._refused_before = 0  # late setpoints the guards of earlier sessions refused
        self._timestamps = _enable_timestamps(sock)

    # --- one telegram
    def answer(self, data: bytes, now: float | None = None) -> tuple[bytes | None, Telegram | None, GuardEvent | None]:
        """The reply to one datagram arriving at ``now`` (s, monotonic; default: now) (None: not a
        telegram, counted as bad), the telegram, and what the guard did."""
        try:
            tel = parse_telegram(data)
        except WireError as e:
            self.stats.bad += 1
            self.stats.rejected[e.kind] = self.stats.rejected.get(e.kind, 0) + 1
            if self.stats.bad == 1:
                self.log(f"{e} (not answered; said once, counted)")
            return None, None, None
        self.stats.telegrams += 1
        now = time.monotonic() if now is None else now
        event = None
        if self.q0 is None or (self._t_last is not None and now - self._t_last > NEW_SESSION_S):
            event = self._new_session(tel)
        elif self._t_last is not None and now - self._t_last > 1.5 * self.cycle_s:
            self.stats.gaps += 1
        self._t_last = now
        if self.q0 is None:  # a telegram without axes cannot anchor AK: answered with no correction
            return reply(tel.ipoc, self.ak, self.sentype), tel, event
        q_new, at_rest = self.inbox.take()
        ak_new = None
        if q_new is not None:
            self.stats.setpoints += 1
            ak_new = np.degrees(q_new) - self.q0
            step = float(np.max(np.abs(ak_new - self.ak)))
            if step > self.max_step:
                event = self._jump(step) or event
                q_new = ak_new = None
            else:
                self._said_jump = False
        q_ref = np.radians(self.q0 + self.ak)  # where the correction has the axes now
        q_cmd, ev = self.guard.step(q_new, at_rest, q_ref)
        if q_new is not None and q_cmd is q_new:
            self.ak = ak_new
        if ev is not None and ev.kind == "hold":
            self.stats.holds += 1
        self.stats.refused = self._refused_before + self.guard.refused + self.stats.jumps
        return reply(tel.ipoc, self.ak, self.sentype), tel, ev or event

    def _new_session(self, tel: Telegram) -> GuardEvent | None:
        start = tel.aspos if tel.aspos is not None else tel.aipos
        if start is None:
            if self.q0 is None and self.stats.telegrams == 1:
                self.log("telegram without <ASPos> or <AIPos>: AK cannot be anchored; answering AK = 0 until one comes")
            return None
        first = self.q0 is None
        self.q0, self.ak = start.copy(), np.zeros(6)
        self._refused_before += self.guard.refused
        self.guard = RobotGuard(dt=self.cycle_s, hold_cycles=self.hold_cycles)
        self.stats.sessions += 1
        where = ", ".join(f"{a} {v:.3f}" for a, v in zip(AXES, start))
        return GuardEvent("session", f"{'' if first else 'new '}RSI session: corrections from {where} deg; waiting for "
                                     "a start of the stream where the robot stands")

    def _jump(self, step: float) -> GuardEvent | None:
        self.stats.jumps += 1
        text = (f"setpoint {step:.3f} deg from the last correction (more than --max-step-deg {self.max_step:g} in one "
                "cycle): refused")
        if self.guard.armed:
            self.stats.holds += 1
            self._said_jump = True
            return self.guard.hold_here(np.radians(self.q0 + self.ak), text + ", holding; a new start where the robot "
                                                                             "stands re-arms it")
        if self._said_jump:
            return None
        self._said_jump = True
        return GuardEvent("refused", text + "; is the robot at the plan's first setpoint? (move it there before RSI_ON)")

    # --- the loop
    def run(self, stop: threading.Event, status_period: float = 1.0) -> RsiStats:
        """Answer telegrams until ``stop``: each reply sent at once, then the robot's state published
        and what happened said; the bridge's status every ``status_period`` s."""
        self.sock.settimeout(0.1)
        silent, t_status = False, time.monotonic() + status_period
        while not stop.is_set():
            try:
                data, addr, t_arrival = self._receive()
            except TimeoutError:
                if not silent and self.stats.telegrams:
                    self.log(f"no telegram for {0.1 * 1e3:.0f} ms: RSI stopped or the link is down (the controller "
                             "stops the robot on its own timeout)")
                    silent = True
                t_status = self._maybe_status(t_status, status_period)
                continue
            out, tel, event = self.answer(data)
            if out is not None:
                self.sock.sendto(out, addr)
                self._sent(t_arrival)
            if silent and tel is not None:
                self.log("telegrams again")
                silent = False
            if tel is not None:
                self._after(tel, addr, event)
            t_status = self._maybe_status(t_status, status_period)
        self.out.status(self.status("stopped"))
        return self.stats

    def _receive(self) -> tuple[bytes, tuple, float]:
        """(datagram, sender, its arrival time on the wall clock: the kernel's stamp where it gives one)."""
        if not self._timestamps:
            data, addr = self.sock.recvfrom(MAX_TELEGRAM + 1)
            return data, addr, time.time()
        data, anc, _, addr = self.sock.recvmsg(MAX_TELEGRAM + 1, socket.CMSG_SPACE(16))
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                s, ns = struct.unpack("qq", payload[:16])
                return data, addr, s + ns * 1e-9
        return data, addr, time.time()

    def _sent(self, t_arrival: float) -> None:
        took = time.time() - t_arrival
        self.stats.replies += 1
        self.stats.reply_max_ms = max(self.stats.reply_max_ms, took * 1e3)
        if took > self.late_s:
            self.stats.late += 1
            if self.stats.late in (1, 10, 100) or self.stats.late % 1000 == 0:
                self.log(f"reply {took * 1e3:.1f} ms after its telegram (late: {self.stats.late} so far)")

    def _after(self, tel: Telegram, addr: tuple, event: GuardEvent | None) -> None:
        """After the reply: the robot's state, the controller's late count, what the guard did."""
        if self.controller != addr:
            self.controller = addr
            self.log(f"telegrams from {addr[0]}:{addr[1]}")
        if tel.aipos is not None:
            self.out.state(np.radians(tel.aipos))
        if tel.delay is not None and tel.delay != self.stats.delay:
            if tel.delay > self.stats.delay:
                self.log(f"the controller counts {tel.delay} late replies (Delay)")
            self.stats.delay = tel.delay
        if event is not None:
            self.log(f"{event.kind}: {event.text}")
            self.out.status(self.status(event.kind, event.text))

    def _maybe_status(self, t_next: float, period: float) -> float:
        now = time.monotonic()
        if now < t_next:
            return t_next
        self.out.status(self.status("following" if self.guard.armed else "holding"))
        return now + period

    def status(self, state: str, text: str = "") -> dict:
        """The bridge's status document (robotlink.RobotOut.status)."""
        return {"bridge": "rsi", "state": state, "text": text, "ak_deg": [round(v, 6) for v in self.ak.tolist()],
                "controller": f"{self.controller[0]}:{self.controller[1]}" if self.controller else None,
                **{k: v for k, v in asdict(self.stats).items()}}


def _enable_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival (Linux); False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return True
    except OSError:
        return False


def open_socket(port: int, host: str = "0.0.0.0") -> socket.socket:
    """The UDP socket the controller sends its telegrams to; a clear error if the port is taken."""
    if not 0 <= port < 65536:
        raise RonafValueError(f"--port {port}: expected 1-65535")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise RonafValueError(f"cannot listen for RSI telegrams on UDP {host}:{port}: {e.strerror}") from None
    return sock
