"""Stream a plan to the simulated cell and watch the status: a small bed (a disc 5 mm across, 0.3 mm
deep) planned with ``ronaf plan``, then ``ronaf serve`` (the streamer, recording the run) and
``ronaf sim`` (the simulated robot, F/T sensor and tracker) started on loopback, and ``ronaf
stream`` sending the plan, while this script subscribes to the streamer's status over zenoh and
prints each change of state.

    python examples/03_stream_to_the_simulated_cell.py [OUT_DIR]   # default ./example-stream

OUT_DIR gets disc.stl, the plan directory plan/ and the recording run.mcap (04 reads it). On a
machine busy with other work, ``--config FILE`` gives ``ronaf serve`` a config (e.g. a ``[safety]``
table with longer input timeouts, docs/CONFIG.md), ``--hold-cycles N`` the simulated robot's
watchdog (``ronaf sim --hold-cycles``) and ``--no-realtime`` runs both without real-time priority
(so that they do not take the cores from other real-time work)."""

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

import trimesh
import zenoh

from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.wire import decode, key
from ronaf.models.io import atomic_write_bytes

RONAF = [sys.executable, "-m", "ronaf.compensation.cli"]  # the `ronaf` command of this interpreter


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(log: Path, text: str, timeout: float = 120.0) -> None:
    """Wait until a process's log says ``text`` (it is ready), or fail naming the log."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.exists() and text in log.read_text():
            return
        time.sleep(0.2)
    raise SystemExit(f"{log} never said {text!r}:\n{log.read_text() if log.exists() else ''}")


def main(out: Path, config: Path | None = None, hold_cycles: int = 3, realtime: bool = True) -> int:
    out.mkdir(parents=True, exist_ok=True)
    disc = trimesh.creation.cylinder(radius=2.5, height=0.3)  # mm
    disc.apply_translation([0.0, 0.0, -0.15])  # its top at z = 0, the bone surface
    atomic_write_bytes(out / "disc.stl", disc.export(file_type="stl"))
    subprocess.run(RONAF + ["plan", str(out / "disc.stl"), "--units", "mm", "--out", str(out / "plan"), "--no-picture"],
                   check=True)

    ep = f"tcp/127.0.0.1:{free_port()}"
    logs = {n: out / f"{n}.log" for n in ("serve", "sim")}
    files = {n: open(f, "w") for n, f in logs.items()}  # noqa: SIM115 - closed below
    serve_config = ["--config", str(config)] if config is not None else []
    rt = [] if realtime else ["--no-realtime"]
    procs = [subprocess.Popen(RONAF + ["serve", "--listen", ep, "--record", str(out / "run.mcap"), "--duration", "120",
                                       *serve_config, *rt], stderr=files["serve"], text=True),
             subprocess.Popen(RONAF + ["sim", "--connect", ep, "--plan", str(out / "plan"), "--duration", "120",
                                       "--hold-cycles", str(hold_cycles), *rt], stderr=files["sim"], text=True)]
    session = zenoh.open(make_config(connect=[ep]))
    last = [None]

    def on_status(sample) -> None:
        status = decode(sample.payload.to_bytes())
        if status.state != last[0]:  # each change of state, with the setpoint it happened at and why
            last[0] = status.state
            print(f"  status: {status.state.name.lower():10s} at setpoint {status.index:5d}  {status.text}", flush=True)

    sub = session.declare_subscriber(key("ronaf", "status"), on_status)
    seen = []  # the simulated robot's state reaching this session: it is connected, the status subscription live
    robot = session.declare_subscriber(key("ronaf", "robot", "state"), lambda sample: seen.append(1) if not seen else None)
    try:
        wait_for(logs["serve"], "waiting for")
        wait_for(logs["sim"], "ronaf sim:")
        end = time.monotonic() + 60.0
        while not seen and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)
        done = subprocess.run(RONAF + ["stream", str(out / "plan"), "--connect", ep, "--timeout", "60"])
        time.sleep(0.3)
        return done.returncode
    finally:
        sub.undeclare()
        robot.undeclare()
        session.close()
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)
        for f in files.values():
            f.close()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", type=Path, default=Path("example-stream"), help="output directory")
    ap.add_argument("--config", type=Path, default=None, help="a config file for ronaf serve")
    ap.add_argument("--hold-cycles", type=int, default=3, help="the simulated robot's watchdog (default 3)")
    ap.add_argument("--no-realtime", action="store_true", help="serve and sim without real-time priority")
    a = ap.parse_args()
    sys.exit(main(a.out, a.config, a.hold_cycles, not a.no_realtime))
