"""``ronaf router | sim | serve | stream | replay``: the service commands."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from ronaf.compensation.cli.common import (
    WIRE,
    add_common,
    add_realtime,
    add_wire,
    run_until_stopped,
    session,
    wait_for_signal,
    wire_profile,
)
from ronaf.models.errors import RonafValueError


# --------------------------------------------------------------------------- router
def add_router(p: argparse.ArgumentParser) -> None:
    add_common(p)
    p.set_defaults(listen=[])


def run_router(args) -> int:
    if not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    s = session(args, "router")
    print(f"ronaf router listening on {', '.join(args.listen)} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    stop = threading.Event()
    wait_for_signal(stop)
    while not stop.wait(0.2):
        pass
    s.close()
    return 0


# --------------------------------------------------------------------------- sim
def add_sim(p: argparse.ArgumentParser) -> None:
    add_common(p, WIRE + ", [sim] (the simulated world, docs/SIMULATOR.md)")
    p.add_argument("--plan", type=Path, default=None, metavar="DIR",
                   help="plan whose bed the simulated arm cuts (the cutting law of the [sim] world on fresh bone "
                        "at the plan's placement); without it the arm runs unloaded")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: run until Ctrl-C)")
    p.add_argument("--no-ft-after", type=float, default=None, metavar="S", help="silence the F/T after this time (tests)")
    p.add_argument("--sensors", default="robot,ft,tracker", metavar="LIST",
                   help="which of the cell's robot, ft and tracker it publishes (default all); with fewer the others come "
                        "from real sensors' drivers (ronaf ft, ronaf tracker) and the stamps are the wall clock's, as theirs")
    p.add_argument("--hold-cycles", type=int, default=3, metavar="N",
                   help="the robot's command watchdog: hold position after N periods without a setpoint (default 3, "
                        "12 ms at 250 Hz), said on stderr; held, it follows again only a streamer at rest where it holds "
                        "(a paused run, resumed by the operator), never a late setpoint (docs/CELL.md)")
    add_wire(p)
    add_realtime(p)


def sim_cell_from_config(cfg: dict, plan=None):
    """The simulated cell of the [sim] table (docs/SIMULATOR.md). Without a ``world`` key it is the
    ``ideal`` world with the planner's own force and compliance (force_scale and compliance_scale 1)
    and no drift, so a stream against it shows the controller's behaviour alone; ``world =
    "realistic"`` gives the dry run's. With a plan, the bed sits at the plan's X_WI and the force is
    the cutting law on the simulated bone, as in the dry run."""
    from ronaf.compensation.sim.world import attach_true_force, make_cell, world_params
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
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.sim.simnode import SimNode

    cfg = read_config(args.config) if args.config else {}
    plan = StreamPlan.from_dir(args.plan) if args.plan else None
    cell = sim_cell_from_config(cfg, plan)
    wire = wire_profile(args, cfg)
    s = session(args)
    sensors = tuple(x.strip() for x in args.sensors.split(",") if x.strip())
    node = SimNode(s, cell, args.cell, ft_enabled=(lambda t: t < args.no_ft_after) if args.no_ft_after is not None else None,
                   wire=wire, sensors=sensors, wall_clock=True if len(sensors) < 3 else None, hold_cycles=args.hold_cycles)
    print(f"ronaf sim: cell {args.cell}, wire {wire.name}, {1 / cell.dt:.0f} Hz, {'plan forces' if plan else 'unloaded'}, "
          f"publishing {', '.join(sensors)}",
          file=sys.stderr, flush=True)
    run_until_stopped(args, cfg, node)
    node.close()
    s.close()
    print(f"robot: {node.setpoints} setpoints taken, held {node.guard.holds} times, "
          f"{node.guard.refused} late setpoints refused",
          file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- serve
def add_serve(p: argparse.ArgumentParser) -> None:
    add_common(p, WIRE + ", [safety], [corrector], [breakthrough] (the stream's settings) and [realtime]")
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="record every message to MCAP")
    p.add_argument("--calibration", type=Path, default=None, metavar="FILE.json",
                   help='JSON with "X_MT" (tool marker -> burr centre) and "X_DI" (patient DRB -> implant): '
                        "switches the tracker correction on")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--clock", choices=("timer", "ft"), default="timer",
                   help="timer: a setpoint every dt on the streamer's clock (default); ft: one per F/T sample, computed "
                        "as it arrives (for a controller clocked by its F/T sensor; a watchdog still ticks when the "
                        "samples stop, so a silent sensor holds and feed-holds as with the timer)")
    p.add_argument("--plan", type=Path, default=None, metavar="DIR",
                   help="a plan directory (ronaf plan) loaded at start, so a start command or service call runs it "
                        "without ronaf stream")
    p.add_argument("--plans-dir", type=Path, default=None, metavar="DIR",
                   help="meshes the plan queryable may plan by name (a request may also carry its mesh; nothing else on "
                        "this host is opened)")
    p.add_argument("--igtl-port", type=int, default=None, metavar="PORT",
                   help="serve OpenIGTLink on PORT (Slicer's default 18944) for 3D Slicer: the commanded and the estimated "
                        "burr (BurrCommandToImplant, BurrToImplant), the status (RonafStatus) and the planned bed "
                        "(PlannedBed); docs/CELL.md")
    p.add_argument("--igtl-any", action="store_true",
                   help="with --igtl-port: accept OpenIGTLink clients from other hosts (default: this host only)")
    p.add_argument("--map-dir", type=Path, default=None, metavar="DIR",
                   help="where each run's local map goes when it ends (map.npz and map.png; default: beside --record, "
                        "else not saved); it is published live on ronaf/<cell>/map either way (docs/NAVIGATION.md)")
    add_wire(p)
    add_realtime(p)


def run_serve(args) -> int:
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.precomp.plandir import StreamPlan
    from ronaf.compensation.service.loop import lateness_summary
    from ronaf.compensation.service.recording import Recorder
    from ronaf.compensation.service.streamer import Streamer

    cfg = read_config(args.config) if args.config else {}
    wire = wire_profile(args, cfg)
    plan = StreamPlan.from_dir(args.plan) if args.plan else None
    rec = Recorder(args.record, profile="ros2" if wire.name == "ros2" else "") if args.record else None
    s = session(args)
    if args.plans_dir is not None and not args.plans_dir.is_dir():
        raise RonafValueError(f"--plans-dir {args.plans_dir}: not a directory")
    acl = cfg.get("zenoh", {}).get("access_control", {})
    vouched = "the operator's certificate (ronaf certs access control)" if acl.get("enabled") and \
        acl.get("default_permission") == "deny" else ""
    from ronaf.compensation.online.tables import corrector_config

    st = Streamer(s, args.cell, config=corrector_config(cfg, args.calibration), recorder=rec, clock=args.clock, wire=wire,
                  plans_dir=args.plans_dir, status_note=args.insecure_note, authenticated=vouched,
                  map_dir=args.map_dir or (args.record.resolve().parent if args.record else None))
    feed = _slicer_feed(args, st)
    st.warm_up()  # every kernel of the cycle compiled or loaded now: a plan's start costs only reading it
    if plan is not None:
        st.load(plan)
    waiting = f"plan {args.plan} loaded, waiting for start" if plan is not None else "waiting for a plan (ronaf stream PLAN_DIR)"
    print(f"ronaf serve: cell {args.cell}, wire {wire.name}, clock {args.clock}, {waiting}", file=sys.stderr, flush=True)
    stats = run_until_stopped(args, cfg, st)
    st.close()
    s.close()
    if feed is not None:
        feed[1].set()
        feed[0].close()
    if rec is not None:
        print(f"recorded {rec.count} messages to {rec.close()}", file=sys.stderr)
    print(json.dumps({"sent": stats.sent, "refused": stats.refused, "rejected": stats.rejected} | lateness_summary(stats)),
          file=sys.stderr)
    return 0


def _slicer_feed(args, st):
    """With --igtl-port: the OpenIGTLink server for 3D Slicer on its own thread, the bed of each
    plan loaded (the plan's shape, in the implant frame); (feed, its stop event) or None."""
    if args.igtl_port is None:
        return None
    from ronaf.compensation.drivers.igtl import SlicerFeed

    feed = SlicerFeed(args.igtl_port, st.shown, local_only=not args.igtl_any)

    def show_bed(plan) -> None:
        try:
            feed.bed = _plan_bed(plan)
            feed.resend_bed()
        except RonafValueError as e:
            print(f"ronaf serve: the plan's bed is not shown in Slicer: {e}", file=sys.stderr)

    st.on_load = show_bed
    stop = threading.Event()
    threading.Thread(target=feed.run, args=(stop,), daemon=True).start()
    print(f"  OpenIGTLink for 3D Slicer on port {args.igtl_port}", file=sys.stderr, flush=True)
    return feed, stop


def _plan_bed(plan):
    """(vertices in m, triangles) of the implant shape a plan was made for, in the implant frame."""
    from ronaf.planner.cavity import load_shape, soundbridge_dummy

    shape = plan.shape
    mesh = soundbridge_dummy() if shape == "dummy" else load_shape(shape) if Path(shape).is_file() else None
    if mesh is None:
        raise RonafValueError(f"the plan's shape {shape!r} is not a file on this host")
    return mesh.vertices, mesh.faces


# --------------------------------------------------------------------------- stream
def add_stream(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Send a plan to the streamer (ronaf serve), start it and follow it to its end, printing its progress and every "
        "change of state with its reason. While it runs, this command is the operator's enabling switch: it sends a "
        "heartbeat every 0.1 s, and if it ends (closed, killed, its host lost) the streamer feed-holds and pauses "
        "within [safety] operator_timeout_ms (500 ms). Ctrl-C asks for a stop. A paused run goes on with "
        "ronaf stream --resume.")
    p.add_argument("plan", type=Path, nargs="?", metavar="PLAN_DIR", help="a plan directory from ronaf "
                                                                          "plan (not with --resume)")
    p.add_argument("--resume", action="store_true",
                   help="go on with the streamer's paused run (after a pause, a lost operator's client, a stale sensor, ...) "
                        "instead of sending a plan, and follow it")
    add_common(p, WIRE)
    add_wire(p)
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after this long (default: plan duration + 60 s)")


def run_stream(args) -> int:
    """Load a plan into the streamer (ronaf/<cell>/run on either profile), start it (a control
    message, or the start service on ros2), follow the status until the run ends; the operator's
    heartbeat all the while. With --resume: resume the paused run and follow it."""
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.service.wire import key

    if (args.plan is None) != args.resume:
        raise RonafValueError("give a PLAN_DIR to stream, or --resume to go on with the paused run (not both)")
    cfg = read_config(args.config) if args.config else {}
    wire = wire_profile(args, cfg)
    data = _checked_payload(args.plan) if args.plan is not None else b""
    s = session(args)
    from ronaf.compensation.service.heartbeat import Heartbeat

    beat = Heartbeat(s, args.cell)
    try:
        client = _StreamClient(s, wire)
        if args.resume:
            time.sleep(0.15)  # a heartbeat first: the resume needs one
            ok, why = client.command("resume")
            if not ok:
                print(f"ronaf stream: the streamer refused to resume: {why}", file=sys.stderr)
                return 2
            return client.follow(None, args.timeout or 24 * 3600.0)
        from ronaf.compensation.service.audit import client_attachment

        t0 = time.monotonic()
        print(f"ronaf stream: sending {args.plan} ({len(data) / 2**20:.0f} MB) to the streamer of cell {args.cell} ...",
              file=sys.stderr, flush=True)
        replies = list(s.get(key(args.cell, "run"), payload=data, timeout=30.0, attachment=client_attachment(s, "ronaf stream")))
        if not replies:
            print(f"ronaf stream: no streamer answered on {key(args.cell, 'run')} (is ronaf serve running and connected?)",
                  file=sys.stderr)
            return 2
        r = replies[0]
        if r.err is not None:
            why = json.loads(r.err.payload.to_bytes()).get("error")
            print(f"ronaf stream: the streamer refused the plan: {why}", file=sys.stderr)
            return 2
        info = json.loads(r.ok.payload.to_bytes())
        print(f"ronaf stream: loaded, {info['rows']} setpoints ({info['duration_s']:.0f} s of milling) in "
              f"{time.monotonic() - t0:.2f} s; starting", file=sys.stderr, flush=True)
        ok, why = client.command("start")
        if not ok:
            print(f"ronaf stream: the streamer refused the start: {why}", file=sys.stderr)
            return 2
        return client.follow(info["rows"], args.timeout or info["duration_s"] + 60.0)
    finally:
        beat.stop()
        s.close()


def _checked_payload(plan: Path) -> bytes:
    """The plan directory packed for the run queryable, checked first where the user may have put a
    fault: plan.npz as ``ronaf plan`` wrote it (its SHA-256 that of plan.json) goes as it is (the
    streamer checks the joint limits on load); CSV files (edited, or made elsewhere) are checked
    here, so a truncated file, a NaN or a joint beyond its limit is named in the user's own files."""
    from ronaf.compensation.precomp.plandir import ARRAYS, check_plan_dir, stream_payload
    from ronaf.compensation.service.plans import pack_files

    files = stream_payload(plan)
    if ARRAYS not in files:
        check_plan_dir(plan)
    return pack_files(files)


class _StreamClient:
    """``ronaf stream``'s view of a streamer: its status and setpoints (counted, for the progress),
    and its commands, on either wire profile. On ros2 it listens without liveliness tokens, so it
    never counts as a subscriber of the setpoints (which is what the streamer's start check asks)."""

    def __init__(self, session, wire) -> None:
        from ronaf.compensation.service.wire import State

        self.s, self.wire = session, wire
        self.done = threading.Event()
        self.last = {"index": 0, "state": None, "text": ""}
        self.final = (State.FINISHED, State.STOPPED, State.PAUSED)
        if wire.name == "ros2":
            r2 = wire.ros2
            keys = (r2.key("status"), r2.key("setpoint"))
        else:
            from ronaf.compensation.service.wire import key

            keys = (key(wire.cell, "status"), key(wire.cell, "robot", "setpoint"))
        self.subs = [session.declare_subscriber(keys[0], self._on_status), session.declare_subscriber(keys[1], self._on_setpoint)]
        self._seq = 0

    def _on_status(self, sample) -> None:
        from ronaf.compensation.service.wire import State, decode

        try:
            if self.wire.name == "ros2":
                from ronaf.compensation.service.ros2.codec import decode_status

                name, _, index, text, _ = decode_status(sample.payload.to_bytes())
                state = State[name.upper()]
            else:
                m = decode(sample.payload.to_bytes())
                state, text = m.state, m.text
        except Exception:  # noqa: BLE001 - not a status this client reads: ignored
            return
        print(f"\n[{state.name.lower()}] {text}", file=sys.stderr, flush=True)
        self.last["state"], self.last["text"] = state, text
        if state in self.final:
            self.done.set()

    def _on_setpoint(self, sample) -> None:
        from ronaf.compensation.service.wire import decode

        if self.wire.name == "ros2":
            self.last["index"] += 1  # the ROS 2 setpoint carries no plan index: counted
            return
        try:
            self.last["index"] = decode(sample.payload.to_bytes()).index
        except Exception:  # noqa: BLE001
            pass

    def command(self, name: str) -> tuple[bool, str]:
        from ronaf.compensation.service.wire import Command, Control, encode, key

        self._seq += 1
        if self.wire.name == "ros2":
            from ronaf.compensation.service.ros2.node import call_trigger

            r2 = self.wire.ros2
            return call_trigger(self.s, r2.domain_id, r2.topics[name], r2.namespace)
        from ronaf.compensation.service.audit import client_attachment

        self.s.put(key(self.wire.cell, "control"), encode(Control(self._seq, time.monotonic(), Command[name.upper()])),
                   attachment=client_attachment(self.s, "ronaf stream"))
        return True, "sent"

    def follow(self, rows: int, timeout: float) -> int:
        from ronaf.compensation.service.wire import State

        stop_requested = threading.Event()
        signal.signal(signal.SIGINT, lambda *a: stop_requested.set())
        deadline = time.monotonic() + timeout
        stopping = False
        heard_by = time.monotonic() + 10.0  # a streamer that takes the run says so on its status within this
        while not self.done.wait(0.25):
            if self.last["state"] is None and time.monotonic() > heard_by:
                print(f"\nronaf stream: no status from the streamer of cell {self.wire.cell} within 10 s: is ronaf serve "
                      "running and connected (--connect)?", file=sys.stderr)
                break
            if stopping and time.monotonic() > deadline:
                print("\nronaf stream: the streamer did not answer the stop within 10 s", file=sys.stderr)
                break
            if rows:
                i = min(self.last["index"], rows)
                print(f"\rstreaming {i}/{rows} setpoints ({100 * i / max(rows, 1):5.1f} %)", end="", file=sys.stderr, flush=True)
            else:
                print(f"\rstreaming, at setpoint {self.last['index']}", end="", file=sys.stderr, flush=True)
            if stop_requested.is_set() or (not stopping and time.monotonic() > deadline):
                self.command("stop")
                stop_requested.clear()
                stopping, deadline = True, time.monotonic() + 10.0
        for x in self.subs:
            x.undeclare()
        state = self.last["state"]
        where = f"{min(self.last['index'], rows)}/{rows}" if rows else f"{self.last['index']}"
        print(f"outcome: {state.name.lower() if state else 'unknown'} at setpoint {where}: {self.last['text']}", file=sys.stderr)
        return 0 if state == State.FINISHED else 1
