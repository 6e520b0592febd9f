"""ATI Net F/T over RDT (Raw Data Transfer, UDP port 49152): the protocol as pure functions, and a
driver that streams the sensor's wrenches onto a wire profile (``ronaf ft netft``).

Requests are 8 bytes, big-endian: uint16 header 0x1234, uint16 command (0x0000 stop, 0x0002 start
high-speed streaming, 0x0042 set software bias), uint32 sample count (0: endless). Each record is
36 bytes, big-endian: uint32 rdt_sequence, uint32 ft_sequence, uint32 status, then Fx Fy Fz Tx Ty
Tz as int32 counts; force = counts / counts_per_force (N), torque = counts / counts_per_torque
(N m). A status word with any of its upper 16 bits set (the error bits; bit 31 is set with every
error) marks the sample over-range. Samples are stamped with the host's clock when they arrive (the
record carries no time).
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.online.messages import Wrench
from ronaf.compensation.service.wire import WireError
from ronaf.models.errors import RonafValueError

RDT_PORT = 49152
RDT_HEADER = 0x1234
STOP, START, BIAS = 0x0000, 0x0002, 0x0042
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
ERROR_BITS = 0xFFFF0000
DEFAULT_COUNTS = 1_000_000.0  # counts per N and per N m as ATI ships the Net F/T configured


def request(command: int, count: int = 0) -> bytes:
    """An RDT request: ``command`` (STOP, START, BIAS), ``count`` samples (0: until stopped)."""
    if command not in (STOP, START, BIAS) or not 0 <= count <= 0xFFFFFFFF:
        raise RonafValueError(f"RDT request: command {command:#06x} / count {count} not valid")
    return REQUEST.pack(RDT_HEADER, command, count)


@dataclass(frozen=True)
class RdtRecord:
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]

    @property
    def overrange(self) -> bool:
        return bool(self.status & ERROR_BITS)


def parse_record(data: bytes) -> RdtRecord:
    """One 36-byte RDT record; WireError("size") for any other length."""
    if len(data) != RECORD.size:
        raise WireError("size", f"RDT record of {len(data)} bytes, {RECORD.size} expected")
    v = RECORD.unpack(data)
    return RdtRecord(v[0], v[1], v[2], v[3:])


def wrench_of(rec: RdtRecord, counts_per_force: float, counts_per_torque: float, R_SN: np.ndarray | None = None,
              p_SN: np.ndarray | None = None) -> np.ndarray:
    """The wrench (N, N m) in ronaf's sensor frame S from a record in the sensor's own frame N
    mounted at (R_SN, p_SN) in S: F_S = R F_N, T_S = R T_N + p x F_S."""
    c = rec.counts
    F = np.array(c[:3], float) / counts_per_force
    T = np.array(c[3:], float) / counts_per_torque
    if R_SN is not None:
        F, T = R_SN @ F, R_SN @ T
    if p_SN is not None:
        T = T + np.cross(p_SN, F)
    return np.concatenate([F, T])


@dataclass
class NetFTStats:
    """What the driver counted: samples published, lost (by rdt_sequence), bad packets, over-range
    samples, stalls (the samples stopped) and restarts (streaming requested again)."""

    published: int = 0
    lost: int = 0
    bad: int = 0
    overrange: int = 0
    stalls: int = 0
    restarts: int = 0
    last_rdt: int | None = None
    rejected: dict = field(default_factory=dict)

    def count_sequence(self, rdt: int) -> None:
        if self.last_rdt is not None:
            gap = (rdt - self.last_rdt) & 0xFFFFFFFF
            if 1 < gap < 0x80000000:  # a jump forward; a repeat or a restart from 0 loses nothing
                self.lost += gap - 1
        self.last_rdt = rdt


class NetFTDriver:
    """Streams a Net F/T at ``address`` onto ``port`` (a wire profile's sensor port): requests
    high-speed streaming (after a software bias with ``bias``), publishes every valid record as a
    Wrench, says when the samples stop for ``stall_s`` and requests streaming again, sends stop on
    ``close``. ``counts_per_force``/``counts_per_torque``: the sensor's calibration; (R_SN, p_SN):
    the sensor's frame in ronaf's sensor frame (default: the same)."""

    def __init__(self, address: tuple[str, int], port, counts_per_force: float = DEFAULT_COUNTS,
                 counts_per_torque: float = DEFAULT_COUNTS, bias: bool = False, R_SN=None, p_SN=None,
                 stall_s: float = 0.1, log=None) -> None:
        for name, v in (("counts per force", counts_per_force), ("counts per torque", counts_per_torque)):
            if not (math.isfinite(v) and v > 0):
                raise RonafValueError(f"{name} must be a positive number, got {v}")
        self.address, self.port = address, port
        self.cpf, self.cpt, self.bias = float(counts_per_force), float(counts_per_torque), bias
        self.R_SN, self.p_SN = R_SN, p_SN
        self.stall_s = stall_s
        self.stats = NetFTStats()
        self.log = log or (lambda text: print(f"ronaf ft netft: {text}", file=sys.stderr, flush=True))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(stall_s)
        self._seq = 0

    def start(self) -> None:
        if self.bias:
            self.sock.sendto(request(BIAS), self.address)
        self.sock.sendto(request(START, 0), self.address)

    def handle(self, data: bytes) -> Wrench | None:
        """One datagram: the Wrench published, or None (counted as bad, or not published)."""
        try:
            rec = parse_record(data)
        except WireError:
            self.stats.bad += 1
            return None
        self.stats.count_sequence(rec.rdt_sequence)
        w = wrench_of(rec, self.cpf, self.cpt, self.R_SN, self.p_SN)
        if rec.overrange:
            self.stats.overrange += 1
        self._seq += 1
        msg = Wrench(self._seq, time.time(), rec.ft_sequence, rec.overrange, w)
        try:
            sent = self.port.publish("ft/wrench", msg)
        except WireError as e:  # beyond any physical range: never forwarded
            self.stats.rejected[e.kind] = self.stats.rejected.get(e.kind, 0) + 1
            return None
        if sent is not None:
            self.stats.published += 1
        return msg

    def run(self, stop: threading.Event) -> NetFTStats:
        """Receive until ``stop``; a stall is said once, and streaming requested again every
        ``stall_s`` until samples come back."""
        self.start()
        stalled = False
        while not stop.is_set():
            try:
                data, _ = self.sock.recvfrom(2048)
            except TimeoutError:
                if not stalled:
                    self.stats.stalls += 1
                    self.log(f"no samples from {self.address[0]}:{self.address[1]} for {self.stall_s * 1e3:.0f} ms: "
                             "requesting streaming again")
                    stalled = True
                self.stats.restarts += 1
                self.sock.sendto(request(START, 0), self.address)
                continue
            except OSError as e:  # e.g. ICMP port unreachable while the sensor is away
                if not stalled:
                    self.log(f"{e}: retrying")
                    stalled = True
                time.sleep(self.stall_s)
                continue
            if stalled:
                self.log("samples again")
                stalled = False
            self.handle(data)
        return self.stats

    def close(self) -> None:
        try:
            self.sock.sendto(request(STOP), self.address)
        except OSError:
            pass
        self.sock.close()
