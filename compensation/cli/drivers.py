"""``ronaf ft netft`` and ``ronaf tracker igtl``: the real cell's sensors onto either wire profile."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ronaf.compensation.cli.common import add_connection, session, stop_event, wire_profile
from ronaf.models.errors import RonafValueError


def _host_port(text: str, default_port: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, default_port
    try:
        p = int(port)
    except ValueError:
        raise RonafValueError(f"{text!r}: the port must be a number (HOST or HOST:PORT)") from None
    if not host or not 0 < p < 65536:
        raise RonafValueError(f"{text!r}: expected HOST or HOST:PORT with a port 1-65535")
    return host, p


def parse_mount(text: str | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``X,Y,Z,RX,RY,RZ`` (mm, degrees; rotations about the fixed x, then y, then z axis) -> (R, p in m)."""
    if text is None:
        return None, None
    from ronaf.models.poses import rot_x, rot_y, rot_z

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not np.all(np.isfinite(v)):
        raise RonafValueError(f"--mount {text!r}: expected six numbers X,Y,Z,RX,RY,RZ (mm, degrees)")
    a = np.radians(v[3:])
    return rot_z(a[2]) @ rot_y(a[1]) @ rot_x(a[0]), np.array(v[:3]) * 1e-3


# --------------------------------------------------------------------------- ft
def add_ft(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="driver", metavar="DRIVER", required=True)
    n = sub.add_parser("netft", help="ATI Net F/T (and successors speaking RDT over UDP)",
                       description="Stream an ATI Net F/T's wrenches (RDT over UDP) onto the F/T key (ronaf wire) or "
                                   "the F/T topic (ros2). Over-range samples (error bits in the status word) are flagged "
                                   "(ronaf wire) or not published (ros2); lost samples are counted by the RDT sequence; "
                                   "when the samples stop it says so and asks for streaming again; on exit it sends stop.")
    n.add_argument("address", metavar="HOST[:PORT]", help="the sensor (port default 49152)")
    n.add_argument("--counts-per-force", type=float, default=1e6, metavar="N",
                   help="counts per N of the sensor's calibration (its web page, 'Counts per Force'; default 1000000)")
    n.add_argument("--counts-per-torque", type=float, default=1e6, metavar="N",
                   help="counts per N m (default 1000000)")
    n.add_argument("--bias", action="store_true", help="set the software bias at start (the tool unloaded!)")
    n.add_argument("--mount", default=None, metavar="X,Y,Z,RX,RY,RZ",
                   help="the sensor's frame in ronaf's sensor frame (mm, degrees about x, y, z; default: the same)")
    _driver_options(n, run_netft)


def _driver_options(p: argparse.ArgumentParser, run) -> None:
    """What every driver takes: --duration, the connection and the wire profile."""
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long (default: until Ctrl-C)")
    add_connection(p)
    p.set_defaults(_driver=run)


def run_driver(args) -> int:
    """``ronaf ft DRIVER`` and ``ronaf tracker DRIVER``: the chosen driver's run."""
    return args._driver(args)


def run_netft(args) -> int:
    from ronaf.compensation.drivers.netft import RDT_PORT, NetFTDriver

    address = _host_port(args.address, RDT_PORT)
    R, p = parse_mount(args.mount)
    return _drive(args, "netft", f"ronaf ft netft: {address[0]}:{address[1]}",
                  lambda port: NetFTDriver(address, port, args.counts_per_force, args.counts_per_torque, args.bias, R, p))


def _drive(args, node: str, what: str, make) -> int:
    """Open the session and the sensor port of the wire profile, run the driver ``make(port)``
    until Ctrl-C or --duration, close everything, print its counts."""
    from ronaf.compensation.cli.configfile import read_config

    wire = wire_profile(args, read_config(args.config) if args.config else {})
    s = session(args)
    port = wire.sim_port(s, node)
    drv = make(port)
    print(f"{what} -> wire {wire.name}, cell {args.cell} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        stats = drv.run(stop_event(args))
    finally:
        if hasattr(drv, "close"):
            drv.close()
        port.close()
        s.close()
    print(json.dumps({k: v for k, v in vars(stats).items() if k != "last_rdt"}), file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- tracker
def add_tracker(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="driver", metavar="DRIVER", required=True)
    g = sub.add_parser("igtl", help="an OpenIGTLink server of TRANSFORMs (PLUS Server: NDI, Atracsys, OptiTrack, ...)",
                       description="Publish an OpenIGTLink server's TRANSFORMs (PLUS: ToolToTracker, ReferenceToTracker, "
                                   "StylusToTracker, ...) as tracker poses: millimetres to metres, the tracker's timestamp "
                                   "as source time, visibility from PLUS's transform status where the message carries it, "
                                   "else from the message's age.")
    g.add_argument("address", metavar="HOST[:PORT]", help="the OpenIGTLink server (port default 18944)")
    g.add_argument("--body", action="append", default=[], metavar="BODY=DEVICE",
                   help="a ronaf body (tool, patient, base, pointer) and the transform that carries it, e.g. "
                        "tool=ToolToTracker (repeatable)")
    g.add_argument("--stale", type=float, default=200.0, metavar="MS",
                   help="without a transform status: a pose older than this counts as not seen (default 200)")
    _driver_options(g, run_igtl)


def run_igtl(args) -> int:
    from ronaf.compensation.drivers.igtl import IGTL_PORT, IgtlTracker, parse_bodies

    devices = parse_bodies(args.body)
    host, igtl_port = _host_port(args.address, IGTL_PORT)
    return _drive(args, "tracker",
                  f"ronaf tracker igtl: {host}:{igtl_port} ({', '.join(f'{b}={d}' for d, b in devices.items())})",
                  lambda port: IgtlTracker(host, igtl_port, devices, port, stale_s=args.stale * 1e-3))
