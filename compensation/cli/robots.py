"""``ronaf robot rsi`` and ``ronaf robot staubli``: bridges between the streamer (either wire profile)
and a real robot controller, with the robot side's watchdog (it holds when the stream stops)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from ronaf.compensation.cli.common import (
    add_connection,
    add_realtime,
    print_realtime,
    realtime_settings,
    session,
    stop_event,
    wire_profile,
)

BRIDGE_PRIORITY = 60  # SCHED_FIFO: above the streamer's cycle (50), whose setpoints it forwards
_STEP_HELP = ("largest change of a joint's command in one cycle, degrees (default 0.5, i.e. 125 deg/s at 4 ms); a "
              "larger jump is refused and the robot holds")


def add_robot(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="driver", metavar="CONTROLLER", required=True)
    r = sub.add_parser("rsi", help="KUKA RSI: answer the controller's RSI telegrams (UDP) with the stream's axis corrections",
                       description="A KUKA RSI endpoint. The controller's RSI ETHERNET object sends a telegram every 4 ms "
                                   "(12 ms on older systems); each is answered at once with AK, the absolute axis "
                                   "correction (degrees) from where the axes were commanded at the session's first "
                                   "telegram to the stream's newest setpoint, and IPOC echoed. AIPos goes onto the wire "
                                   "as the robot's state. Without a setpoint for --hold-cycles telegrams the reply holds "
                                   "the last AK (the robot stands still) until a new start where the robot stands. Its "
                                   "thread runs on SCHED_FIFO 60 by default, above ronaf serve's cycle. The "
                                   "controller's set-up (ETHERNET object, SENTYPE, AXISCORR, timeout): docs/CELL.md.")
    r.add_argument("--port", type=int, default=49152, help="UDP port the controller sends to (default 49152)")
    r.add_argument("--bind", default="0.0.0.0", metavar="ADDR", help="address to listen on (default all)")
    r.add_argument("--sentype", default="ronaf", help="the Type of the reply, the SENTYPE of the RSI configuration "
                                                     "(default ronaf)")
    r.add_argument("--late-ms", type=float, default=2.0, metavar="MS",
                   help="a reply sent later than this after its telegram arrived is counted late (default 2)")
    r.add_argument("--cycle-ms", type=float, default=4.0, metavar="MS",
                   help="the RSI cycle (default 4; 12 on older systems): telegrams more than 1.5 cycles apart are "
                        "counted as gaps")
    _common(r, run_rsi)
    s = sub.add_parser("staubli", help="Staubli CS8/CS9: stream to the VAL3 ros_server (simple_message over TCP)",
                       description="A client of ROS-Industrial's VAL3 ros_server (staubli_val3_driver) on a CS8/CS9 "
                                   "controller: each setpoint becomes a JOINT_TRAJ_PT request on the motion port (reply "
                                   "awaited), the state port's JOINT_POSITION goes onto the wire as the robot's state, "
                                   "its STATUS (e-stopped, in error, motion not possible, drives off) as the robot's "
                                   "faults, on which the streamer feed-holds. Any hold, fault or exit sends "
                                   "STOP_TRAJECTORY. The controller's set-up: docs/CELL.md.")
    s.add_argument("host", metavar="HOST", help="the controller")
    s.add_argument("--motion-port", type=int, default=11000, help="the VAL3 server's motion port (default 11000)")
    s.add_argument("--state-port", type=int, default=11002, help="its state port (default 11002)")
    s.add_argument("--byte-swap", action="store_true", help="big-endian messages (a controller that swaps)")
    s.add_argument("--queue", type=int, default=3, metavar="N",
                   help="points sent ahead of where the controller reports the arm, at most (default 3: 12 ms at 4 ms)")
    s.add_argument("--reply-timeout-ms", type=float, default=500.0, metavar="MS",
                   help="a point's reply must come within this, else the robot holds (default 500)")
    _common(s, run_staubli)


def _common(p: argparse.ArgumentParser, run) -> None:
    p.add_argument("--max-step-deg", type=float, default=0.5, metavar="DEG", help=_STEP_HELP)
    p.add_argument("--hold-cycles", type=int, default=3, metavar="N",
                   help="cycles without a setpoint before the robot holds (default 3: 12 ms at 4 ms)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: until Ctrl-C)")
    add_connection(p)
    add_realtime(p)
    p.set_defaults(_robot=run)


def run_robot(args) -> int:
    return args._robot(args)


def _bridge(args, what: str, make) -> int:
    """Open the session and the wire profile's robot port, run the bridge ``make(inbox, out)`` on this
    thread (with the real-time settings) until Ctrl-C or --duration, close, print its counts."""
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.drivers.robotlink import RobotOut, SetpointInbox
    from ronaf.compensation.service.realtime import enter_realtime, leave_realtime
    from ronaf.models.errors import RonafValueError

    if args.hold_cycles < 1:
        raise RonafValueError(f"--hold-cycles must be 1 or more, got {args.hold_cycles}")
    cfg = read_config(args.config) if args.config else {}
    wire = wire_profile(args, cfg)
    rt = realtime_settings(args, cfg)
    table = cfg.get("realtime", {})
    if rt.priority is not None and args.realtime_priority is None and "priority" not in table:
        rt = replace(rt, priority=BRIDGE_PRIORITY)  # the controller's deadline first, then the streamer's cycle
    if rt.priority is not None and "cpu_latency" not in table:
        rt = replace(rt, cpu_latency=True)  # a sleeping core is slow to wake for the controller's packet
    s = session(args)
    port = wire.sim_port(s, "robot")
    inbox, out = SetpointInbox(port), RobotOut(s, port, args.cell)
    stop = stop_event(args)
    try:
        bridge = make(inbox, out)
        print(f"{what} -> wire {wire.name}, cell {args.cell} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        print_realtime(enter_realtime(rt))
        try:
            stats = bridge.run(stop)
        finally:
            leave_realtime(rt)
    finally:
        inbox.close()
        out.close()
        port.close()
        s.close()
    print(json.dumps(vars(stats)), file=sys.stderr)
    return 0


def run_rsi(args) -> int:
    from ronaf.compensation.drivers.rsi import RsiBridge, open_socket

    sock = open_socket(args.port, args.bind)
    try:
        return _bridge(args, f"ronaf robot rsi: UDP {args.bind}:{args.port}",
                       lambda inbox, out: RsiBridge(sock, inbox, out, args.sentype, args.max_step_deg, args.hold_cycles,
                                                    args.late_ms, args.cycle_ms * 1e-3))
    finally:
        sock.close()


def run_staubli(args) -> int:
    from ronaf.compensation.drivers.staubli import StaubliBridge
    from ronaf.models.robot import Robot

    return _bridge(args, f"ronaf robot staubli: {args.host}:{args.motion_port} (motion), {args.state_port} (state)",
                   lambda inbox, out: StaubliBridge(args.host, inbox, out, args.motion_port, args.state_port,
                                                    args.byte_swap, 0.004, args.hold_cycles * 0.004, args.max_step_deg,
                                                    args.queue, args.reply_timeout_ms * 1e-3, Robot().v_max))
