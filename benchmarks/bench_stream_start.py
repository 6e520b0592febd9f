"""How soon the robot moves after `ronaf stream`: `ronaf serve` and `ronaf sim` as processes, then,
a few times over, `ronaf stream PLAN` launched and timed to the first setpoint of the running plan
(state running) at a subscriber standing in for the robot controller; each stream then stopped
(SIGINT: the client asks for a stop). Also `ronaf --version` and `ronaf --help`, timed.

    python benchmarks/bench_stream_start.py                 # a 35 mm bed (about 290 000 setpoints), planned first
    python benchmarks/bench_stream_start.py --plan DIR      # any plan directory
    python benchmarks/bench_stream_start.py --runs 10

Prints each run's time to the first running setpoint and what `ronaf stream` said on the way, then
the median and worst.
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RONAF = [sys.executable, "-m", "ronaf.compensation.cli.main"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def big_plan(d: Path) -> Path:
    """`ronaf plan` of a disc 35 mm across and 2.5 mm deep."""
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2.5e-3, 17.5e-3, 17.5e-3, 256).translate((0, 0, -2.5e-3)))
    mesh.apply_scale(1e3)
    mesh.export(d / "bed35.stl")
    subprocess.run(RONAF + ["plan", str(d / "bed35.stl"), "--out", str(d / "plan"), "--no-picture"], check=True, cwd=ROOT)
    return d / "plan"


def timed(argv: list[str], n: int = 5) -> float:
    """Median wall time (s) of running ``ronaf argv``."""
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run(RONAF + argv, capture_output=True, check=True, cwd=ROOT)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plan", type=Path, default=None, help="a plan directory (default: a 35 mm bed, planned first)")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    import zenoh

    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.service.config import make_config
    from ronaf.compensation.service.wire import State, decode, key

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; python {platform.python_version()}")
    print(f"ronaf --version {timed(['--version']):.2f} s, ronaf --help {timed(['--help']):.2f} s (median of 5)")
    with tempfile.TemporaryDirectory() as tmp:
        plan_dir = args.plan or big_plan(Path(tmp))
        n = StreamPlan.from_dir(plan_dir).n
        ep = f"tcp/127.0.0.1:{free_port()}"
        serve = subprocess.Popen(RONAF + ["serve", "--listen", ep], cwd=ROOT, stderr=subprocess.PIPE, text=True)
        ready = threading.Event()

        def watch_serve() -> None:
            for line in serve.stderr:
                if "waiting for" in line:
                    ready.set()

        threading.Thread(target=watch_serve, daemon=True).start()
        sim = subprocess.Popen(RONAF + ["sim", "--connect", ep, "--plan", str(plan_dir)], cwd=ROOT,
                               stderr=subprocess.DEVNULL)
        s = zenoh.open(make_config(connect=[ep]))
        first = {"t": None}
        robot_seen = threading.Event()

        def on_setpoint(sample) -> None:
            try:
                m = decode(sample.payload.to_bytes())
            except Exception:  # noqa: BLE001 - not a setpoint of ours
                return
            if first["t"] is None and m.state == State.RUNNING:
                first["t"] = time.perf_counter()

        subs = [s.declare_subscriber(key("ronaf", "robot", "setpoint"), on_setpoint),
                s.declare_subscriber(key("ronaf", "robot", "state"), lambda _s: robot_seen.set())]
        times = []
        try:
            if not (ready.wait(300) and robot_seen.wait(120)):
                sys.exit("ronaf serve or ronaf sim did not come up")
            print(f"plan {plan_dir}: {n} setpoints")
            for k in range(args.runs):
                first["t"] = None
                t0 = time.perf_counter()
                cli = subprocess.Popen(RONAF + ["stream", str(plan_dir), "--connect", ep], cwd=ROOT,
                                       stderr=subprocess.PIPE, text=True)
                said = []

                def read_cli(p=cli, said=said, t0=t0) -> None:
                    for line in p.stderr:
                        if line.startswith("ronaf stream:"):
                            said.append(f"{time.perf_counter() - t0:5.2f} s {line.strip()}")

                th = threading.Thread(target=read_cli, daemon=True)
                th.start()
                t_end = time.monotonic() + 60
                while first["t"] is None and time.monotonic() < t_end and cli.poll() is None:
                    time.sleep(0.005)
                if first["t"] is None:
                    cli.kill()
                    sys.exit(f"run {k}: no running setpoint within 60 s")
                times.append(first["t"] - t0)
                time.sleep(0.5)
                cli.send_signal(signal.SIGINT)  # the client asks the streamer for a stop
                cli.wait(timeout=30)
                th.join(timeout=5)
                print(f"run {k}: first running setpoint {times[-1]:.2f} s after ronaf stream was launched")
                for line in said:
                    print("   " + line)
                time.sleep(1.0)
        finally:
            for sub in subs:
                sub.undeclare()
            s.close()
            for p in (serve, sim):
                p.send_signal(signal.SIGINT)
            for p in (serve, sim):
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    print(f"first running setpoint after ronaf stream: median {np.median(times):.2f} s, worst {max(times):.2f} s "
          f"over {len(times)} runs")


if __name__ == "__main__":
    main()
