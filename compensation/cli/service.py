"""``ronaf router | sim | serve | stream | replay``: the service commands."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path


from ronaf.compensation.online.config import corrector_config
from ronaf.models.errors import RonafValueError

MM = 1e-3


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--cell", default="ronaf", help="cell name: keys are ronaf/<cell>/... (default ronaf)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML: [zenoh] settings (TLS, authentication, access control), [sim], [safety]")
    p.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")


def _session(args, mode: str = "peer"):
    import zenoh

    from ronaf.compensation.service.config import make_config

    return zenoh.open(make_config(mode, args.listen, args.connect, args.config, args.scouting))


def add_realtime(p: argparse.ArgumentParser) -> None:
    p.add_argument("--realtime-priority", type=int, default=None, metavar="1-99",
                   help="SCHED_FIFO priority of the cycle thread (default 50, or [realtime] priority; zenoh's threads "
                        "one below); where the OS does not permit it, a warning and normal scheduling")
    p.add_argument("--no-realtime", action="store_true",
                   help="no real-time scheduling, no memory lock, the garbage collector left on (as a plain Python loop)")


def realtime_settings(args, cfg: dict):
    """RealtimeSettings from --no-realtime / --realtime-priority and the config's [realtime] table
    (priority, lock_memory, gc_off)."""
    from ronaf.compensation.service.realtime import RealtimeSettings

    if getattr(args, "no_realtime", False):
        return RealtimeSettings.off()
    table = dict(cfg.get("realtime", {}))
    unknown = set(table) - {"priority", "lock_memory", "gc_off"}
    if unknown:
        raise RonafValueError(f"[realtime]: unknown keys {sorted(unknown)} (known: priority, lock_memory, gc_off)")
    if getattr(args, "realtime_priority", None) is not None:
        table["priority"] = args.realtime_priority
    return RealtimeSettings(**table)


def _print_realtime(verdicts: dict) -> None:
    for what, v in verdicts.items():
        print(f"  real-time {what}: {v}", file=sys.stderr, flush=True)


def _run_until_stopped(args, cfg: dict, node):
    """Run a node's periodic loop (``node.run``) with the real-time settings until Ctrl-C, SIGTERM
    or --duration, saying what the OS granted; returns its stats."""
    stop = threading.Event()
    _wait_for_signal(stop)
    if args.duration:
        threading.Timer(args.duration, stop.set).start()
    rt = realtime_settings(args, cfg)
    threading.Timer(0.5, lambda: _print_realtime(node.realtime)).start()
    return node.run(stop, realtime=rt)


def _wait_for_signal(stop: threading.Event) -> None:
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())


# --------------------------------------------------------------------------- router
def add_router(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.set_defaults(listen=[])


def run_router(args) -> int:
    if not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    s = _session(args, "router")
    print(f"ronaf router listening on {', '.join(args.listen)} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    stop = threading.Event()
    _wait_for_signal(stop)
    while not stop.wait(0.2):
        pass
    s.close()
    return 0


# --------------------------------------------------------------------------- sim
def add_sim(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.add_argument("--plan", type=Path, default=None, metavar="DIR",
                   help="plan whose bed the simulated arm cuts (the cutting law of the [sim] world on fresh bone "
                        "at the plan's placement); without it the arm runs unloaded")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: run until Ctrl-C)")
    p.add_argument("--no-ft-after", type=float, default=None, metavar="S", help="silence the F/T after this time (tests)")
    add_realtime(p)


def sim_cell_from_config(cfg: dict, plan=None):
    """The simulated cell of the [sim] table (docs/SIMULATOR.md). Without a ``world`` key it is the
    ``ideal`` world with the planner's own force and compliance (force_scale and compliance_scale 1)
    and no drift, so a stream against it shows the controller's behaviour alone; ``world =
    "realistic"`` gives the dry run's. With a plan, the bed sits at the plan's X_WI and the force is
    the cutting law on the simulated bone, as in the dry run."""
    from ronaf.compensation.dryrun.world import attach_true_force, make_cell, world_params
    from ronaf.models.robot import Robot

    sim = dict(cfg.get("sim", {}))
    nominal = {} if "world" in sim else {"force_scale": 1.0, "compliance_scale": 1.0, "drift_mm": 0.0}
    world = world_params(nominal | sim, default_world="ideal")
    if plan is not None:
        cell = make_cell(world, plan.X_WI, plan.dt)
        attach_true_force(cell, plan, plan.X_WI, world, plan.material, plan.tool_radius)
        cell.reset(plan.q[0])
    else:
        robot = Robot()
        cell = make_cell(world, robot.X_WT(robot.nominal_q), robot=robot)
        cell.reset(cell.robot.nominal_q)
    return cell


def run_sim(args) -> int:
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.service.simnode import SimNode
    from ronaf.compensation.service.config import read_config

    cfg = read_config(args.config) if args.config else {}
    plan = StreamPlan.from_dir(args.plan) if args.plan else None
    cell = sim_cell_from_config(cfg, plan)
    s = _session(args)
    node = SimNode(s, cell, args.cell, ft_enabled=(lambda t: t < args.no_ft_after) if args.no_ft_after is not None else None)
    print(f"ronaf sim: cell {args.cell}, {1 / cell.dt:.0f} Hz, {'plan forces' if plan else 'unloaded'}", file=sys.stderr, flush=True)
    _run_until_stopped(args, cfg, node)
    node.close()
    s.close()
    return 0


# --------------------------------------------------------------------------- serve
def add_serve(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="record every message to MCAP")
    p.add_argument("--calibration", type=Path, default=None, metavar="FILE.json",
                   help='JSON with "X_MT" (tool marker -> burr centre) and "X_DI" (patient DRB -> implant): '
                        "switches the tracker correction on")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--clock", choices=("timer", "ft"), default="timer",
                   help="timer: a setpoint every dt on the streamer's clock (default); ft: one per F/T sample, computed "
                        "as it arrives (for a controller clocked by its F/T sensor; a watchdog still ticks when the "
                        "samples stop, so a silent sensor holds and feed-holds as with the timer)")
    add_realtime(p)


def run_serve(args) -> int:
    from ronaf.compensation.service.recording import Recorder
    from ronaf.compensation.service.streamer import Streamer
    from ronaf.compensation.service.loop import lateness_summary
    from ronaf.compensation.service.config import read_config

    cfg = read_config(args.config) if args.config else {}
    rec = Recorder(args.record) if args.record else None
    s = _session(args)
    st = Streamer(s, args.cell, config=corrector_config(cfg, args.calibration), recorder=rec, clock=args.clock)
    print(f"ronaf serve: cell {args.cell}, clock {args.clock}, waiting for a plan (ronaf stream PLAN_DIR)", file=sys.stderr, flush=True)
    stats = _run_until_stopped(args, cfg, st)
    st.close()
    s.close()
    if rec is not None:
        print(f"recorded {rec.count} messages to {rec.close()}", file=sys.stderr)
    print(json.dumps({"sent": stats.sent, "refused": stats.refused, "rejected": stats.rejected} | lateness_summary(stats)),
          file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- stream
def add_stream(p: argparse.ArgumentParser) -> None:
    p.add_argument("plan", type=Path, metavar="PLAN_DIR", help="a plan directory from ronaf plan")
    add_common(p)
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="give up after this long (default: plan duration + 60 s)")


def run_stream(args) -> int:
    from ronaf.compensation.service.plans import pack_plan
    from ronaf.compensation.service.wire import Command, Control, State, decode, encode, key

    data = pack_plan(args.plan)
    s = _session(args)
    done = threading.Event()
    last = {"index": 0, "state": None, "text": ""}
    outcome = {}

    def on_status(sample):
        try:
            m = decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            return
        print(f"\n[{m.state.name.lower()}] {m.text}", file=sys.stderr, flush=True)
        last["state"], last["text"] = m.state, m.text
        if m.state in (State.FINISHED, State.STOPPED, State.PAUSED):
            outcome["state"] = m.state
            done.set()

    def on_setpoint(sample):
        try:
            last["index"] = decode(sample.payload.to_bytes()).index
        except Exception:  # noqa: BLE001
            pass

    subs = [s.declare_subscriber(key(args.cell, "status"), on_status),
            s.declare_subscriber(key(args.cell, "robot", "setpoint"), on_setpoint)]
    replies = list(s.get(key(args.cell, "run"), payload=data, timeout=30.0))
    if not replies:
        print(f"ronaf stream: no streamer answered on {key(args.cell, 'run')} (is ronaf serve running and connected?)", file=sys.stderr)
        s.close()
        return 2
    r = replies[0]
    if r.err is not None:
        print(f"ronaf stream: the streamer refused the plan: {json.loads(r.err.payload.to_bytes()).get('error')}", file=sys.stderr)
        s.close()
        return 2
    info = json.loads(r.ok.payload.to_bytes())
    rows = info["rows"]
    s.put(key(args.cell, "control"), encode(Control(1, time.monotonic(), Command.START)))
    stop_requested = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop_requested.set())
    deadline = time.monotonic() + (args.timeout or info["duration_s"] + 60.0)
    while not done.wait(0.25):
        print(f"\rstreaming {last['index']}/{rows} setpoints ({100 * last['index'] / max(rows, 1):5.1f} %)",
              end="", file=sys.stderr, flush=True)
        if stop_requested.is_set() or time.monotonic() > deadline:
            s.put(key(args.cell, "control"), encode(Control(2, time.monotonic(), Command.STOP)))
            stop_requested.clear()
            deadline = time.monotonic() + 10.0
    for x in subs:
        x.undeclare()
    s.close()
    state = outcome.get("state")
    print(f"outcome: {state.name.lower() if state else 'unknown'} at setpoint {last['index']}/{rows}: {last['text']}", file=sys.stderr)
    return 0 if state == State.FINISHED else 1


# --------------------------------------------------------------------------- replay
def add_replay(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="a recording from ronaf serve --record")
    add_common(p)
    p.add_argument("--publish", action="store_true", help="re-publish the messages on zenoh at the recorded pace")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor with --publish (default 1)")


def run_replay(args) -> int:
    from ronaf.compensation.service.recording import read_recording, summarize

    summ = summarize(args.file)
    print(f"recording {args.file}: {sum(summ['counts'].values())} messages over {summ['span_s']:.2f} s, {summ['invalid']} invalid")
    for k, n in sorted(summ["counts"].items()):
        print(f"  {n:8d}  {k}")
    for t, state, text in summ["status"]:
        print(f"  status {state.lower():10s} {text}")
    if args.publish:
        from ronaf.compensation.service.wire import encode

        s = _session(args)
        t_first = None
        t_start = time.monotonic()
        for k, t, m in read_recording(args.file):
            if isinstance(m, Exception):
                continue
            t_first = t if t_first is None else t_first
            wait = (t - t_first) / args.speed - (time.monotonic() - t_start)
            if wait > 0:
                time.sleep(wait)
            s.put(k, encode(m))
        s.close()
    return 0
