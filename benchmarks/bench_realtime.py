"""The stream's cycle on a busy machine: `ronaf serve` + `ronaf sim` + `ronaf stream` for 120 s at
250 Hz, with two CPU-bound processes running beside them, once with the real-time settings (the
default: SCHED_FIFO, memory locked, no garbage collection in the cycle) and once with
--no-realtime, side by side.

Prints, per run: the setpoints' largest gap at the receiver while the plan runs (a subscriber in
this process standing in for the robot controller, itself on SCHED_FIFO in the real-time run), and
the deadline misses of the streamer's loop while the plan runs (a tick starting more than dt/2
late) with its lateness p50/p99/max.

    python benchmarks/bench_realtime.py              # 120 s each, about 5 minutes
    python benchmarks/bench_realtime.py --seconds 30 # shorter

Needs the permission to use SCHED_FIFO (root, or CAP_SYS_NICE) for the real-time run to differ.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.realtime import RealtimeSettings, enter_realtime, leave_realtime
from ronaf.compensation.service.wire import State, decode, key

DT = 0.004


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _normal_scheduling() -> None:
    """In a child: the normal scheduler (a child inherits this process's real-time class)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def burners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_normal_scheduling) for _ in range(n)]


def record_setpoints(session) -> tuple[list, threading.Lock, object]:
    """Subscribe the setpoints on ``session``: (arrivals as (perf_counter s, state), their lock, the
    subscriber)."""
    arrivals: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_setpoint(sample) -> None:
        t = time.perf_counter()
        try:
            m = decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - counted as a gap if it matters
            return
        with lock:
            arrivals.append((t, int(m.state)))

    return arrivals, lock, session.declare_subscriber(key("ronaf", "robot", "setpoint"), on_setpoint)


def one_run(plan: Path, seconds: float, realtime: bool, load: int) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rt_flag = [] if realtime else ["--no-realtime"]
    hogs = burners(load)
    serve = subprocess.Popen(["ronaf", "serve", "--listen", ep, "--duration", str(seconds + 25)] + rt_flag,
                             stderr=subprocess.PIPE, text=True, preexec_fn=_normal_scheduling)
    time.sleep(3.0)
    sim = subprocess.Popen(["ronaf", "sim", "--connect", ep, "--plan", str(plan), "--duration", str(seconds + 20)] + rt_flag,
                           stderr=subprocess.DEVNULL, preexec_fn=_normal_scheduling)
    rx_settings = RealtimeSettings(priority=60, lock_memory=False, gc_off=False) if realtime else None
    s = zenoh.open(make_config(connect=[ep]))
    if rx_settings is not None:
        enter_realtime(rx_settings)  # this process's zenoh threads: the receiver is a real-time controller
    arrivals, lock, sub = record_setpoints(s)
    time.sleep(3.0)
    stream = subprocess.run(["ronaf", "stream", str(plan), "--connect", ep, "--timeout", str(seconds)],
                            stderr=subprocess.DEVNULL, preexec_fn=_normal_scheduling)
    time.sleep(1.0)
    sub.undeclare()
    s.close()
    for p in (sim,):
        p.wait(timeout=60)
    _, err = serve.communicate(timeout=120)
    for h in hogs:
        h.kill()
    if rx_settings is not None:
        leave_realtime(rx_settings)
        for t in os.listdir("/proc/self/task"):  # back to normal: the next run's children must not inherit it
            try:
                os.sched_setscheduler(int(t), os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
    stats = json.loads([ln for ln in err.splitlines() if ln.startswith("{")][-1])
    a = np.array(arrivals)
    running = a[a[:, 1] == int(State.RUNNING)]
    gaps = np.diff(running[:, 0]) if len(running) > 1 else np.zeros(1)
    verdicts = [ln.strip() for ln in err.splitlines() if "real-time" in ln]
    return {"realtime": realtime, "setpoints_running": len(running), "max_gap_ms": float(gaps.max() * 1e3),
            "gaps_over_3dt": int((gaps > 3 * DT).sum()), "ticks": stats["run_ticks"],
                         "deadline_misses": stats["run_deadline_misses"],
            "miss_pct": 100.0 * stats["run_deadline_misses"] / max(stats["run_ticks"], 1),
            "late_p50_us": stats["run_late_p50_us"], "late_p99_us": stats["run_late_p99_us"],
                         "late_max_us": stats["run_late_max_us"],
            "stream_rc": stream.returncode, "verdicts": verdicts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="streaming time per run (default 120)")
    ap.add_argument("--load", type=int, default=2, help="CPU-bound processes beside the cell (default 2)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        plan = Path(d) / "plan"
        subprocess.run(["ronaf", "plan", "--out", str(plan), "--no-picture"], check=True, stderr=subprocess.DEVNULL)
        print(f"machine: {os.cpu_count()} cores; {args.seconds:g} s per run at {1 / DT:.0f} Hz, {args.load} "
              f"CPU-bound processes beside")
        rows = [one_run(plan, args.seconds, rt, args.load) for rt in (True, False)]
    print(f"{'settings':<14}{'setpoints':>10}{'max gap':>10}{'gaps>3dt':>10}{'ticks':>8}{'misses':>8}{'miss %':>8}"
          f"{'late p50':>10}{'p99':>9}{'max':>10}")
    for r in rows:
        print(f"{'real-time' if r['realtime'] else 'no-realtime':<14}{r['setpoints_running']:>10}{r['max_gap_ms']:>8.1f}ms"
              f"{r['gaps_over_3dt']:>10}{r['ticks']:>8}{r['deadline_misses']:>8}{r['miss_pct']:>8.3f}"
              f"{r['late_p50_us']:>8.0f}us{r['late_p99_us']:>7.0f}us{r['late_max_us'] / 1e3:>8.1f}ms")
    for r in rows:
        for v in r["verdicts"]:
            print(f"  {'real-time' if r['realtime'] else 'no-realtime'}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
