"""``ronaf certs init | config``: a cell's certificates and each role's [zenoh] table."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ronaf.models.io import atomic_write_text


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    i = sub.add_parser("init", help="a CA and a certificate for each role of a cell",
                       description="Make the cell's CA and one certificate per role (streamer, robot, ft, "
                                   "tracker, operator, sim; "
                                   "common name <cell>-<role>), valid for localhost, 127.0.0.1 and every --host. Copy the "
                                   "CA, and each role's certificate and key, to the host that plays the role; keep ca-key.pem "
                                   "offline.")
    i.add_argument("dir", type=Path, metavar="DIR", help="where the certificates go")
    i.add_argument("--cell", required=True, metavar="NAME", help="the cell's name (the key prefix ronaf/NAME)")
    i.add_argument("--host", action="append", default=[], metavar="NAME|ADDRESS",
                   help="a host name or address the streamer (or a router) listens on (repeatable)")
    i.add_argument("--force", action="store_true", help="replace an existing CA (every old certificate stops working)")
    i.set_defaults(_certs=_init)
    c = sub.add_parser("config", help="the [zenoh] table of a role: mutual TLS, and the access control on the streamer",
                       description="Write the TOML a role's commands take with --config: mutual TLS with the cell's CA and "
                                   "the role's certificate; for the streamer also a default-deny access-control policy "
                                   "(docs/SECURITY.md). Endpoints are then tls/HOST:PORT.")
    c.add_argument("dir", type=Path, metavar="DIR", help="the directory of ronaf certs init")
    c.add_argument("--role", required=True, choices=("streamer", "robot", "ft", "tracker", "operator", "sim"),
                   help="the role of the host the table is for (sim: ronaf sim playing robot, F/T and tracker at once)")
    c.add_argument("--ros2", action="store_true", help="also allow the ros2 profile's topics, services and graph")
    c.add_argument("--ros2-config", type=Path, default=None, metavar="FILE",
                   help="with --ros2: a TOML whose [ros2] table names the domain and topics (default: ronaf's defaults)")
    c.add_argument("--out", type=Path, default=None, metavar="FILE.toml", help="where to write it (default: print it)")
    c.set_defaults(_certs=_config)


def run(args: argparse.Namespace) -> int:
    return args._certs(args)


def _init(args: argparse.Namespace) -> int:
    from ronaf.compensation.service.certs import init_cell

    files = init_cell(args.dir, args.cell, tuple(args.host), args.force)
    print(f"cell {args.cell}: CA {files['ca']}")
    for role, f in files.items():
        if role != "ca":
            print(f"  {role:9s} {f} (common name {args.cell}-{role})")
    print(f"next: ronaf certs config {args.dir} --role ROLE --out ROLE.toml, on each host; keep {args.dir / 'ca-key.pem'} "
          "off the cell")
    return 0


def _config(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.service.certs import role_table, toml_of
    from ronaf.compensation.service.ros2.names import Ros2Settings

    ros2 = Ros2Settings.from_config(read_config(args.ros2_config) if args.ros2_config else {}) if args.ros2 else None
    text = toml_of(role_table(args.dir, args.role, ros2))
    if args.out is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(args.out, text)
        print(f"wrote {args.out}: ronaf ... --config {args.out} with tls/ endpoints", file=sys.stderr)
    return 0
