"""The nodes' periodic loop at wall-clock pace with deadline monitoring, and the zenoh callbacks they hand out."""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
import zenoh

log = logging.getLogger("ronaf.service")


class Lateness:
    """How late a loop's ticks started (s), in constant memory however long it runs: a count per
    logarithmic bin (BINS_PER_DECADE from 0.1 us to 10 s), the number and the largest. Quantiles are
    the upper edge of their bin (within 5 %)."""

    BINS_PER_DECADE, LO, DECADES = 50, 1e-7, 8

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS_PER_DECADE * self.DECADES + 1, np.int64)
        self.n, self.max = 0, 0.0

    def __len__(self) -> int:
        return self.n

    def add(self, late: float) -> None:
        i = 0 if late <= self.LO else min(int(math.log10(late / self.LO) * self.BINS_PER_DECADE) + 1, len(self.counts) - 1)
        self.counts[i] += 1
        self.n += 1
        if late > self.max:
            self.max = late

    def quantile(self, q: float) -> float:
        """The q-quantile (s; 0 when empty)."""
        if self.n == 0:
            return 0.0
        i = int(np.searchsorted(np.cumsum(self.counts), q * self.n))
        return min(self.LO * 10 ** (i / self.BINS_PER_DECADE), self.max)


@dataclass
class Stats:
    ticks: int = 0
    sent: int = 0
    refused: int = 0
    deadline_misses: int = 0
    lateness: Lateness = field(default_factory=Lateness)
    # the same while a plan runs (the streamer: RUNNING, HOLD, FEED_HOLD, RETRACT), where a late tick matters
    run_deadline_misses: int = 0
    run_lateness: Lateness = field(default_factory=Lateness)
    rejected: dict = field(default_factory=dict)


def run_periodic(fn, stop: threading.Event, dt: float, stats: Stats, housekeeping=None, active=None) -> Stats:
    """Call ``fn`` every dt until ``stop``; ``housekeeping()`` after each call may do work that is
    no cycle's (it returns True when it did): the next deadline is then taken afresh, not counted late.
    ``active()``: whether a run is in progress (its ticks are also counted in ``run_*``)."""
    t0 = time.perf_counter()
    k = 0
    while not stop.is_set():
        k += 1
        deadline = t0 + k * dt
        while True:
            rest = deadline - time.perf_counter()
            if rest <= 0:
                break
            time.sleep(rest - 0.001 if rest > 0.0015 else 0.0)  # coarse sleep, then yield until the deadline
        late = time.perf_counter() - deadline
        stats.lateness.add(late)
        running = active is not None and active()
        if running:
            stats.run_lateness.add(late)
        if late > dt / 2:
            stats.deadline_misses += 1
            stats.run_deadline_misses += running
            if late > 5 * dt:  # far behind (e.g. the machine stalled): skip ahead rather than burst
                k += int(late / dt)
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - the loop must survive (the corrector's own errors are handled in the tick)
            log.error("periodic tick failed", exc_info=e)
            count_tick_error(stats, e)
        if housekeeping is not None and housekeeping():
            t0, k = time.perf_counter(), 0
    return stats


def count_tick_error(stats: Stats, e: Exception) -> None:
    k = "tick_error:" + type(e).__name__
    stats.rejected[k] = stats.rejected.get(k, 0) + 1


def weak_callback(method):
    """A callback for zenoh that calls ``method`` while its object lives, without keeping it alive.
    zenoh may hold a declared callback after ``undeclare`` returns (its threads drop it later, or
    only with the session), and a bound method would keep the node with its corrector and ruckig's
    objects alive that long (at exit nanobind reports them as leaked)."""
    ref = weakref.WeakMethod(method)

    def call(*args):
        m = ref()
        return m(*args) if m is not None else None

    return call


def polled_handler():
    """A FIFO channel for a polled subscriber. Large: a full channel blocks the publisher, which in
    a shared session is the polling thread itself."""
    return zenoh.handlers.FifoChannel(4096)


def lateness_summary(stats: Stats) -> dict:
    """Ticks, deadline misses and lateness (us) over the whole loop, and (``run_*``) over the ticks
    while a plan ran."""
    out = {}
    for prefix, lat, misses in (("", stats.lateness, stats.deadline_misses),
                                ("run_", stats.run_lateness, stats.run_deadline_misses)):
        out |= {f"{prefix}ticks": len(lat), f"{prefix}deadline_misses": misses,
                f"{prefix}late_p50_us": lat.quantile(0.5) * 1e6, f"{prefix}late_p99_us": lat.quantile(0.99) * 1e6,
                f"{prefix}late_max_us": lat.max * 1e6}
    return out
