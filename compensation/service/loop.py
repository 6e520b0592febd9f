"""The nodes' periodic loop at wall-clock pace with deadline monitoring, and the zenoh callbacks they hand out."""

from __future__ import annotations

import logging
import threading
import time
import weakref
from dataclasses import dataclass, field

import numpy as np
import zenoh

log = logging.getLogger("ronaf.service")


@dataclass
class Stats:
    ticks: int = 0
    sent: int = 0
    refused: int = 0
    deadline_misses: int = 0
    lateness: list = field(default_factory=list)
    # the same while a plan runs (the streamer: RUNNING, HOLD, FEED_HOLD, RETRACT), where a late tick matters
    run_deadline_misses: int = 0
    run_lateness: list = field(default_factory=list)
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
        stats.lateness.append(late)
        running = active is not None and active()
        if running:
            stats.run_lateness.append(late)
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
    for prefix, lateness, misses in (("", stats.lateness, stats.deadline_misses), ("run_", stats.run_lateness, stats.run_deadline_misses)):
        lat = np.array(lateness) if lateness else np.zeros(1)
        out |= {f"{prefix}ticks": len(lateness), f"{prefix}deadline_misses": misses,
                f"{prefix}late_p50_us": float(np.percentile(lat, 50) * 1e6), f"{prefix}late_p99_us": float(np.percentile(lat, 99) * 1e6),
                f"{prefix}late_max_us": float(lat.max() * 1e6)}
    return out
