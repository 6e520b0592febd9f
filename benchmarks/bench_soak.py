"""A soak: `ronaf serve` + `ronaf sim` with the default (real-time) settings, the dummy plan streamed
again and again by `ronaf stream` for MINUTES (default 30), two CPU-bound processes beside them.

Prints, over the whole soak and per stream: the streamer's deadline misses while a plan runs (a
tick starting more than dt/2 late), the largest gap between setpoints at a receiver standing in for
the robot controller (on SCHED_FIFO, as a controller's thread is), how many gaps exceed 3 dt and how many
are of more than 3 cycles (the gap over dt rounded: three setpoints or more missing in a row), and
the resident memory of `ronaf serve` and `ronaf sim` sampled every 10 s (its growth from the first
minute to the end is what "flat" means here).

    python benchmarks/bench_soak.py                 # 30 minutes
    python benchmarks/bench_soak.py --minutes 5     # shorter

Needs the permission to use SCHED_FIFO (root, or CAP_SYS_NICE) for the real-time settings to apply.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime import DT, _normal_scheduling, burners, free_port, record_setpoints  # noqa: E402

from ronaf.compensation.service.config import make_config  # noqa: E402
from ronaf.compensation.service.realtime import RealtimeSettings, enter_realtime  # noqa: E402
from ronaf.compensation.service.wire import State  # noqa: E402


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), from /proc."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="how long to stream (default 30)")
    ap.add_argument("--load", type=int, default=2, help="CPU-bound processes beside the cell (default 2)")
    args = ap.parse_args()
    seconds = args.minutes * 60.0
    with tempfile.TemporaryDirectory() as d:
        plan = Path(d) / "plan"
        subprocess.run(["ronaf", "plan", "--out", str(plan), "--no-picture"], check=True, stderr=subprocess.DEVNULL)
        ep = f"tcp/127.0.0.1:{free_port()}"
        log = open(Path(d) / "serve.log", "w+")  # noqa: SIM115 - closed below
        serve = subprocess.Popen(["ronaf", "serve", "--listen", ep, "--duration", str(seconds + 120)], stderr=log, text=True,
                                 preexec_fn=_normal_scheduling)
        while "waiting for" not in Path(d, "serve.log").read_text():
            time.sleep(0.2)
        sim = subprocess.Popen(["ronaf", "sim", "--connect", ep, "--plan", str(plan), "--duration", str(seconds + 110)],
                               stderr=subprocess.DEVNULL, preexec_fn=_normal_scheduling)
        s = zenoh.open(make_config(connect=[ep]))
        enter_realtime(RealtimeSettings(priority=60, lock_memory=False, gc_off=False))
        arrivals, lock, sub = record_setpoints(s)
        time.sleep(3.0)
        hogs = burners(args.load)
        memory: list[tuple[float, float, float]] = []
        stop = threading.Event()

        def sample_memory() -> None:
            t0 = time.monotonic()
            while not stop.wait(10.0):
                memory.append((time.monotonic() - t0, rss_mb(serve.pid), rss_mb(sim.pid)))

        th = threading.Thread(target=sample_memory, daemon=True)
        th.start()
        t_end, runs = time.monotonic() + seconds, []
        print(f"machine: {os.cpu_count()} cores; {args.minutes:g} min of streaming at {1 / DT:.0f} Hz, {args.load} CPU-bound "
              "processes beside", flush=True)
        while time.monotonic() < t_end:
            left = t_end - time.monotonic()
            t0 = time.perf_counter()
            r = subprocess.run(["ronaf", "stream", str(plan), "--connect", ep, "--timeout", str(max(left, 5.0))],
                               stderr=subprocess.PIPE, text=True, preexec_fn=_normal_scheduling)
            said = [x for x in r.stderr.replace("\r", "\n").splitlines() if x.strip() and not x.startswith("streaming")]
            outcome = [x for x in said if x.startswith("outcome")]
            if r.returncode != 0 and not any("stop requested" in x for x in said):
                print("  ronaf stream said: " + " | ".join(said[-6:]), flush=True)
            with lock:
                a = np.array([x for x in arrivals if x[0] >= t0])
            run = a[a[:, 1] == int(State.RUNNING)] if len(a) else np.zeros((0, 2))
            gaps = np.diff(run[:, 0]) if len(run) > 1 else np.zeros(1)
            runs.append({"setpoints": len(run), "max_gap_ms": float(gaps.max() * 1e3),
                         "gaps_over_3dt": int((gaps > 3 * DT).sum()),
                         "missed_3": int((np.rint(gaps / DT) > 3).sum()),  # three setpoints or more missing in a row
                         "outcome": outcome[-1] if outcome else f"rc {r.returncode}"})
            print(f"  stream {len(runs)}: {runs[-1]['setpoints']} setpoints running, max gap {runs[-1]['max_gap_ms']:.1f} ms, "
                  f"{runs[-1]['gaps_over_3dt']} gaps > 3 dt, {runs[-1]['missed_3']} of more than 3 cycles; "
                  f"{runs[-1]['outcome']}", flush=True)
        stop.set()
        for h in hogs:
            h.kill()
        sub.undeclare()
        s.close()
        for p in (sim, serve):  # Ctrl-C: serve prints its figures as it ends
            p.send_signal(signal.SIGINT)
        sim.wait(timeout=120)
        serve.wait(timeout=120)
        log.seek(0)
        stats = json.loads([ln for ln in log.read().splitlines() if ln.startswith("{")][-1])
        log.close()
    mem = np.array(memory)
    first = mem[mem[:, 0] >= 60.0][0] if (mem[:, 0] >= 60.0).any() else mem[0]
    last = mem[-1]
    miss = 100.0 * stats["run_deadline_misses"] / max(stats["run_ticks"], 1)
    print(f"deadline misses while running: {stats['run_deadline_misses']} of {stats['run_ticks']} ({miss:.3f} %), "
          f"lateness p50 {stats['run_late_p50_us']:.0f} us, p99 {stats['run_late_p99_us']:.0f} us, max "
          f"{stats['run_late_max_us'] / 1e3:.1f} ms")
    print(f"setpoints at the receiver: max gap {max(r['max_gap_ms'] for r in runs):.1f} ms, "
          f"{sum(r['gaps_over_3dt'] for r in runs)} gaps > 3 dt, {sum(r['missed_3'] for r in runs)} of more than 3 "
          f"cycles (three setpoints or more missing) over {sum(r['setpoints'] for r in runs)} setpoints")
    print(f"memory (MB) serve {first[1]:.1f} at {first[0]:.0f} s -> {last[1]:.1f} at {last[0]:.0f} s (max "
          f"{mem[:, 1].max():.1f}); "
          f"sim {first[2]:.1f} -> {last[2]:.1f} (max {mem[:, 2].max():.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
