"""KUKA RSI on loopback: how fast `ronaf robot rsi` answers the controller's telegrams while the plan
streams. `ronaf serve` + `ronaf sim` (as the F/T and tracker) + `ronaf robot rsi` + a fake KUKA
controller (a process of its own, on SCHED_FIFO where permitted, a telegram every 4 ms; written
here from RSI's telegram layout, axes following AK) + `ronaf stream` of the dummy plan, again and
again for --seconds; with two CPU-bound processes beside them (--load) and without, side by side.

Prints per run, over the telegrams sent while the streams ran: their number, the replies back
within 1 ms and before the next telegram (RSI counts the others late), the reply time p50 / p99 /
p99.9 / max at the controller, IPOC mismatches, and the bridge's own counts (its late replies,
holds, the controller's Delay). --plan streams another plan; --serve-config gives ronaf serve a
config file; RONAF_BENCH_DEBUG=1 prints when each stream started and each late reply came.

    python benchmarks/bench_rsi.py                # 60 s each, about 5 minutes
    python benchmarks/bench_rsi.py --seconds 300
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DT = 0.004
FAKE = r'''
import json, os, re, socket, sys, time
import numpy as np
port, seconds, out = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
q0 = np.array([float(x) for x in sys.argv[4].split(",")])
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(70))
except OSError:
    pass
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
ak, late, ipoc, lat, wrong, sent, late_at = np.zeros(6), 0, 0, [], 0, 0, []
t_next = time.perf_counter()
t_end = t_next + seconds
sent_at = []
while time.perf_counter() < t_end:
    ipoc += 4
    a = " ".join(f'A{i + 1}="{v:.4f}"' for i, v in enumerate(q0 + ak))
    t0 = time.perf_counter()
    sent_at.append(time.time())
    s.sendto(f'<Rob Type="KUKA"><RIst X="0" Y="0" Z="0" A="0" B="0" C="0"/><AIPos {a}/><ASPos {a}/>'
             f'<Delay D="{late}"/><IPOC>{ipoc}</IPOC></Rob>'.encode(), ("127.0.0.1", port))
    sent += 1
    t_next += 0.004
    got = None
    while (rest := t_next - time.perf_counter()) > 0:
        s.settimeout(rest)
        try:
            d = s.recv(4096)
        except OSError:
            break
        m = re.search(rb"<IPOC>(\d+)</IPOC>", d)
        if m and int(m.group(1)) == ipoc:
            got = time.perf_counter() - t0
            v = dict(re.findall(rb'(A[1-6])="([-0-9.]+)"', d))
            ak = np.array([float(v[f"A{i}".encode()]) for i in range(1, 7)])
        elif not m or int(m.group(1)) > ipoc:
            wrong += 1
    if got is None:
        late += 1
        lat.append(float("inf"))
        late_at.append(time.time())
    else:
        lat.append(got)
    while (rest := t_next - time.perf_counter()) > 0:
        time.sleep(rest)
json.dump({"sent_at": sent_at, "late_at": late_at, "sent": sent, "late": late, "wrong_ipoc": wrong, "latency": lat,
           "ak": ak.tolist()}, open(out, "w"))
'''


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _normal() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def one_run(plan: Path, seconds: float, load: int, q0_deg: np.ndarray, serve_args: list[str]) -> dict:
    ep, udp = f"tcp/127.0.0.1:{free_port()}", free_port(socket.SOCK_DGRAM)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_normal) for _ in range(load)]
    procs = [subprocess.Popen(["ronaf", "serve", "--listen", ep, "--duration", str(seconds + 40)] + serve_args,
                              stderr=subprocess.DEVNULL)]
    time.sleep(3.0)
    procs.append(subprocess.Popen(["ronaf", "sim", "--connect", ep, "--plan", str(plan), "--sensors", "ft,tracker",
                                   "--duration", str(seconds + 35)], stderr=subprocess.DEVNULL))
    bridge = subprocess.Popen(["ronaf", "robot", "rsi", "--port", str(udp), "--bind", "127.0.0.1", "--connect", ep,
                               "--duration", str(seconds + 30)], stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)
    with tempfile.TemporaryDirectory() as d:
        res = Path(d) / "fake.json"
        fake = subprocess.Popen([sys.executable, "-c", FAKE, str(udp), str(seconds + 5), str(res),
                                 ",".join(f"{v:.6f}" for v in q0_deg)])
        time.sleep(3.0)
        t_end = time.monotonic() + seconds
        streams = 0
        starts = []
        while time.monotonic() < t_end:
            starts.append(time.time())
            subprocess.run(["ronaf", "stream", str(plan), "--connect", ep, "--timeout", "20"], stderr=subprocess.DEVNULL,
                           timeout=t_end - time.monotonic() + 60)
            streams += 1
        t_last = time.time()
        fake.wait(timeout=60)
        r = json.loads(res.read_text())
    _, err = bridge.communicate(timeout=120)
    for p in procs:
        p.wait(timeout=120)
    for h in hogs:
        h.kill()
    stats = json.loads([ln for ln in err.splitlines() if ln.startswith("{")][-1])
    if os.environ.get("RONAF_BENCH_DEBUG"):
        print("stream starts", [round(t - starts[0], 2) for t in starts], "lates at",
              [round(t - starts[0], 2) for t in r["late_at"]])
    during = (np.array(r["sent_at"]) >= starts[0]) & (np.array(r["sent_at"]) <= t_last)  # while the streams ran
    lat = np.array(r["latency"])[during] * 1e3
    r["sent"], r["late"] = int(during.sum()), int((~np.isfinite(lat)).sum())
    ok = lat[np.isfinite(lat)]
    lat = np.where(np.isfinite(lat), lat, 1e3 * DT * 10)  # no reply in time: counted as ten cycles late
    return {"load": load, "sent": r["sent"], "in_time": len(ok), "within_1ms": int((lat <= 1.0).sum()), "late": r["late"],
            "wrong_ipoc": r["wrong_ipoc"], "p50": np.percentile(ok, 50), "p99": np.percentile(lat, 99),
            "p999": np.percentile(lat, 99.9), "max": ok.max(), "streams": streams, "bridge": stats}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="telegrams per run for this long (default 60)")
    ap.add_argument("--loads", default="0,2", help="CPU-bound processes beside, one run each (default 0,2)")
    ap.add_argument("--plan", default=None, metavar="DIR", help="the plan to stream (default: ronaf plan's dummy)")
    ap.add_argument("--serve-config", default=None, metavar="FILE", help="a config file for ronaf serve")
    args = ap.parse_args()
    from ronaf.compensation.precomp.plandir import StreamPlan

    with tempfile.TemporaryDirectory() as d:
        plan = Path(args.plan) if args.plan else Path(d) / "plan"
        if not args.plan:
            subprocess.run(["ronaf", "plan", "--out", str(plan), "--no-picture"], check=True, stderr=subprocess.DEVNULL)
        q0 = np.degrees(StreamPlan.from_dir(plan).q[0])
        print(f"machine: {os.cpu_count()} cores; {args.seconds:g} s of telegrams per run every {DT * 1e3:.0f} ms")
        serve_args = ["--config", args.serve_config] if args.serve_config else []
        rows = [one_run(plan, args.seconds, int(n), q0, serve_args) for n in re.split(r"\s*,\s*", args.loads)]
    print(f"{'load':<6}{'telegrams':>10}{'<= 1 ms':>10}{'in time':>10}{'late':>6}{'IPOC bad':>9}{'p50':>8}{'p99':>8}"
          f"{'p99.9':>8}{'max':>8}  bridge: late, holds, Delay")
    for r in rows:
        b = r["bridge"]
        print(f"{r['load']:<6}{r['sent']:>10}{100 * r['within_1ms'] / r['sent']:>9.2f}%{100 * r['in_time'] / r['sent']:>9.2f}%"
              f"{r['late']:>6}{r['wrong_ipoc']:>9}{r['p50']:>6.2f}ms{r['p99']:>6.2f}ms{r['p999']:>6.2f}ms{r['max']:>6.2f}ms"
              f"  {b['late']}, {b['holds']}, {b['delay']}  ({r['streams']} streams)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
