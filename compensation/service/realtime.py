"""What the operating system offers a real-time loop: a real-time scheduling class for the cycle's
threads, memory locked in RAM, the CPUs kept out of deep idle states between cycles, and the
garbage collector kept out of the cycle.

Each setting is applied where the OS permits it and otherwise reported (and warned about) rather
than raised: a stream without real-time priority still runs, with more deadline misses on a busy
machine (benchmarks/bench_realtime.py measures both). Linux only; elsewhere everything is reported
as not available.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import threading
import warnings
from dataclasses import dataclass

from ronaf.models.errors import RonafValueError

MCL_CURRENT, MCL_FUTURE = 1, 2
GIL_SWITCH_S = 0.0005


@dataclass(frozen=True)
class RealtimeSettings:
    """``priority``: SCHED_FIFO priority (1-99) of the thread that runs the cycle; the process's other
    threads (zenoh's, which carry the setpoints out) get ``priority - 1``; None leaves the scheduler
    alone. ``lock_memory``: mlockall, so no page of the process is swapped out or faulted in during a
    cycle. ``gc_off``: no automatic garbage collection while the loop runs; the loop collects
    between runs instead (``collect_between_runs``). ``cpu_latency``: ask the kernel's power
    management for no idle state slower to leave than 0 us while the process runs
    (/dev/cpu_dma_latency): a core that sleeps deeply between two cycles takes hundreds of
    microseconds to wake for the next one (on a VM, its host's halt polling). Off by default: it
    helps a loop that waits on another machine's packets on an otherwise idle host (the RSI bridge
    turns it on), and on a 2-core VM beside CPU-bound work it made the streamer's gaps worse
    (benchmarks/README.md)."""

    priority: int | None = 50
    lock_memory: bool = True
    gc_off: bool = True
    cpu_latency: bool = False

    def __post_init__(self) -> None:
        if self.priority is not None and not 1 <= int(self.priority) <= 99:
            raise RonafValueError(f"real-time priority must be 1-99 (or off), got {self.priority}")

    @classmethod
    def from_table(cls, table: dict) -> "RealtimeSettings":
        """The settings of a config's [realtime] table: unknown keys and wrong types named."""
        from ronaf.models.errors import checked_value

        unknown = set(table) - set(cls.__dataclass_fields__)
        if unknown:
            raise RonafValueError(f"[realtime]: unknown keys {sorted(unknown)} (known: {', '.join(cls.__dataclass_fields__)})")
        types = {k: f.type for k, f in cls.__dataclass_fields__.items()}
        return cls(**{k: checked_value("realtime", k, v, types[k]) for k, v in table.items()})

    @classmethod
    def off(cls) -> "RealtimeSettings":
        return cls(priority=None, lock_memory=False, gc_off=False, cpu_latency=False)


def _set_fifo(tid: int, priority: int) -> None:
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


def enter_realtime(settings: RealtimeSettings) -> dict[str, str]:
    """Apply ``settings`` from the thread that will run the cycle; returns what was done per setting
    ("ok ..." or why not), and warns once for each that was asked for and refused."""
    done: dict[str, str] = {}
    if settings.priority is not None:
        try:
            _set_fifo(0, int(settings.priority))  # 0: the calling thread
            others = 0
            me = threading.get_native_id()
            for t in os.listdir("/proc/self/task"):
                if int(t) == me:
                    continue
                try:
                    _set_fifo(int(t), max(int(settings.priority) - 1, 1))
                    others += 1
                except OSError:
                    pass
            done["scheduler"] = (f"ok: SCHED_FIFO {settings.priority} (cycle), {max(settings.priority - 1, 1)} "
                                 f"({others} other threads)")
        except (AttributeError, PermissionError, OSError) as e:
            done["scheduler"] = f"not permitted: {e} (run as root, or grant CAP_SYS_NICE / an rtprio limit)"
    if settings.lock_memory:
        libc_name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            done["memory"] = "ok: locked (mlockall)"
        except (OSError, AttributeError, TypeError) as e:
            done["memory"] = f"not permitted: {e} (raise the memlock limit, ulimit -l)"
    if settings.cpu_latency:
        done["cpu latency"] = _hold_cpu_latency()
    if settings.gc_off:
        gc.collect()
        gc.freeze()
        gc.disable()
        done["gc"] = "ok: frozen after start-up, automatic collection off while streaming"
    if settings.priority is not None:
        # a thread waiting for the GIL gets it after at most this long (5 ms by default): zenoh's
        # callback threads hold it for tens of microseconds at a time
        sys.setswitchinterval(GIL_SWITCH_S)
        done["gil"] = f"ok: switch interval {GIL_SWITCH_S * 1e3:g} ms"
    for what, verdict in done.items():
        if not verdict.startswith("ok"):
            warnings.warn(f"real-time {what}: {verdict}", RuntimeWarning, stacklevel=2)
    return done


_LATENCY_FD: int | None = None  # /dev/cpu_dma_latency, held open while the process runs


def _hold_cpu_latency() -> str:
    """Request a CPU wake-up latency of 0 us (PM QoS) for as long as this process lives: the request
    holds while the file stays open, and the kernel drops it when the process ends."""
    global _LATENCY_FD
    if _LATENCY_FD is not None:
        return "ok: /dev/cpu_dma_latency held at 0 us"
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, (0).to_bytes(4, sys.byteorder))
    except OSError as e:
        return f"not permitted: {e.strerror or e} (/dev/cpu_dma_latency needs root)"
    _LATENCY_FD = fd
    return "ok: /dev/cpu_dma_latency held at 0 us"


def leave_realtime(settings: RealtimeSettings) -> None:
    """Undo what ``enter_realtime`` did to the garbage collector (the scheduler and the memory lock
    end with the thread and the process)."""
    if settings.gc_off:
        gc.enable()
        gc.unfreeze()
    if settings.priority is not None:
        sys.setswitchinterval(0.005)


def collect_between_runs() -> None:
    """A full collection, then everything that survives is frozen out of later scans, and the memory
    freed handed back to the OS (``release_free_memory``): for the pause between two plans, never
    inside a run."""
    gc.collect()
    gc.freeze()
    release_free_memory()


def release_free_memory() -> None:
    """Hand the C heap's free memory back to the OS (glibc's malloc_trim; nothing elsewhere): the
    arrays of the plan before, freed, would otherwise stay in the process's resident size, which
    grows with every plan loaded until the heap's fragments happen to fit the next one."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass
