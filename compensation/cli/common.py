"""What the commands on the cell's wire share: the zenoh connection's and the wire profile's options,
the session they open, the real-time settings of a periodic node and the signals that stop it."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

ZENOH = "[zenoh] (TLS, authentication, access control)"
WIRE = ZENOH + ", [wire] and [ros2] (the wire profile, docs/ROS2.md)"


def add_common(p: argparse.ArgumentParser, tables: str = ZENOH) -> None:
    """The zenoh connection's options; ``tables``: the config tables the command reads, for its
    --config help."""
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--cell", default="ronaf", help="cell name: keys are ronaf/<cell>/... (default ronaf)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help=f"TOML the command reads {tables} from (every key: docs/CONFIG.md)")
    p.add_argument("--scouting", action="store_true", help="enable multicast scouting (off by default)")
    p.add_argument("--insecure", action="store_true",
                   help="allow endpoints beyond this host without mutual TLS or user/password authentication (refused "
                        "by default: anyone on the network could start the robot); a warning at start and in the status")


def add_wire(p: argparse.ArgumentParser) -> None:
    """--wire: the wire profile (ronaf's own or ROS 2)."""
    p.add_argument("--wire", choices=("ronaf", "ros2"), default=None,
                   help="wire profile: ronaf (ronaf's own messages on ronaf/<cell>/..., docs/PROTOCOL.md) or ros2 (a ROS 2 "
                        "node of an rmw_zenoh graph: CDR on the ros2_control topics, docs/ROS2.md); default: the config's "
                        "[wire] profile, else ronaf")


def add_connection(p: argparse.ArgumentParser, tables: str = WIRE) -> None:
    """What a command on the cell's wire takes: the zenoh connection and the wire profile."""
    add_common(p, tables)
    add_wire(p)


def wire_profile(args, cfg: dict):
    """The WireProfile of --wire, [wire] and [ros2], with the URDF's joint names as the default on
    the ros2 profile (ronaf's own wire carries joint vectors in the URDF's order, without names)."""
    from ronaf.compensation.service.profiles import WireProfile

    names: tuple[str, ...] = ()
    ros2 = (getattr(args, "wire", None) or cfg.get("wire", {}).get("profile")) == "ros2"
    if ros2 and not cfg.get("ros2", {}).get("joint_names"):
        from ronaf.models.robot import Robot

        names = Robot().joint_names
    return WireProfile.from_config(cfg, getattr(args, "wire", None), args.cell, names)


def session(args, mode: str = "peer"):
    """The zenoh session of the command's --listen, --connect, --config and --scouting, in ``mode``
    ("peer", "client", "router"); endpoints beyond this host without mutual TLS or authentication
    are refused unless --insecure, and then said on stderr and kept in ``args.insecure_note``."""
    import zenoh

    from ronaf.compensation.service.config import exposed_endpoints, make_config

    cfg = make_config(mode, args.listen, args.connect, args.config, args.scouting, getattr(args, "insecure", False))
    exposed = exposed_endpoints(args.listen, args.connect, args.config)
    if exposed:
        print(f"WARNING: {', '.join(exposed)} without mutual TLS or authentication (--insecure): any host that reaches "
              "it can start the robot and feed the corrector", file=sys.stderr, flush=True)
    args.insecure_note = f"insecure: {', '.join(exposed)} unauthenticated" if exposed else ""
    return zenoh.open(cfg)


def add_realtime(p: argparse.ArgumentParser) -> None:
    """--realtime-priority and --no-realtime: the real-time settings of a periodic node."""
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
    if getattr(args, "realtime_priority", None) is not None:
        table["priority"] = args.realtime_priority
    return RealtimeSettings.from_table(table)


def print_realtime(verdicts: dict) -> None:
    """What the OS granted of the real-time settings, a line each on stderr."""
    for what, v in verdicts.items():
        print(f"  real-time {what}: {v}", file=sys.stderr, flush=True)


def stop_event(args) -> threading.Event:
    """The event a command's loop runs until: set by Ctrl-C, SIGTERM or after --duration (a daemon
    timer: a stop before it ends the process at once)."""
    stop = threading.Event()
    wait_for_signal(stop)
    if getattr(args, "duration", None):
        t = threading.Timer(args.duration, stop.set)
        t.daemon = True
        t.start()
    return stop


def run_until_stopped(args, cfg: dict, node):
    """Run a node's periodic loop (``node.run``) with the real-time settings until Ctrl-C, SIGTERM
    or --duration, saying what the OS granted; returns its stats."""
    stop = stop_event(args)
    t = threading.Timer(0.5, lambda: print_realtime(node.realtime))
    t.daemon = True
    t.start()
    rt = realtime_settings(args, cfg)
    return node.run(stop, realtime=rt)


def wait_for_signal(stop: threading.Event) -> None:
    """Ctrl-C and SIGTERM set ``stop`` (the command ends its loop and closes what it opened)."""
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
