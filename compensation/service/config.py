"""zenoh sessions, the configuration from endpoints and a TOML file's [zenoh] table."""

from __future__ import annotations

import ipaddress
import json
import tomllib
from pathlib import Path

import zenoh

from ronaf.models.errors import FileFormatError, RonafValueError


class InsecureExposure(RonafValueError):
    """An endpoint beyond this host without mutual TLS or user/password authentication."""


HOW_TO_SECURE = (
    "Set up the cell with mutual TLS (ronaf certs init DIR --cell NAME, then ronaf certs config DIR --role ROLE for "
    "each host's [zenoh] table, tls/ endpoints) or zenoh's user/password authentication ([zenoh.transport.auth.usrpwd]); "
    "or pass --insecure ([zenoh] insecure = true) to expose it anyway, on a network you trust")


def is_local(endpoint: str) -> bool:
    """An endpoint on this host only: a Unix socket, or an address on the loopback interface."""
    proto, _, rest = endpoint.partition("/")
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    host = rest.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def exposure(endpoints: list[str], zenoh_table: dict) -> list[str]:
    """The endpoints that would be reachable from other hosts without authentication: not local,
    and neither mutual TLS on a tls/ or quic/ endpoint nor user/password authentication configured."""
    flat = dict(flatten_table(zenoh_table))
    usrpwd = any(k.startswith("transport/auth/usrpwd/") and k.rsplit("/", 1)[-1] in ("user", "dictionary_file") and v
                 for k, v in flat.items())
    mtls = flat.get("transport/link/tls/enable_mtls") is True
    return [e for e in endpoints if not is_local(e) and not usrpwd and not (mtls and e.split("/", 1)[0] in ("tls", "quic"))]


def exposed_endpoints(listen, connect, config_file: str | Path | None = None) -> list[str]:
    """The endpoints of a command line and config file that ``make_config`` refuses without insecure."""
    table = dict(read_config(config_file).get("zenoh", {})) if config_file else {}
    table.pop("insecure", None)
    return exposure(list(listen) + list(connect), table)


def make_config(mode: str = "peer", listen: list[str] | tuple = (), connect: list[str] | tuple = (),
                config_file: str | Path | None = None, scouting: bool = False, insecure: bool = False) -> zenoh.Config:
    """A zenoh config: explicit endpoints, multicast scouting off unless asked; a TOML file's
    ``[zenoh]`` table holds further zenoh settings as dotted JSON5 paths (TLS, authentication,
    access control), e.g. ``"transport/link/tls/root_ca_certificate" = "ca.pem"``. An endpoint
    beyond this host without mutual TLS or user/password authentication raises InsecureExposure,
    unless ``insecure`` (or ``[zenoh] insecure = true``)."""
    if mode not in ("peer", "router", "client"):
        raise RonafValueError(f"zenoh mode must be peer, router or client, got {mode!r}")
    table = dict(read_config(config_file).get("zenoh", {})) if config_file else {}
    insecure = bool(table.pop("insecure", False)) or insecure
    exposed = exposure(list(listen) + list(connect), table)
    if exposed and not insecure:
        raise InsecureExposure(f"{', '.join(exposed)} would let any host on the network start the robot, move the burr "
                               f"and feed the corrector: refused. {HOW_TO_SECURE}.")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scouting)))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for path, value in flatten_table(table):
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def read_config(path: str | Path) -> dict:
    """A ronaf config file (TOML) as a dict (the command line checks it whole before use:
    compensation/cli/configfile.py)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise FileFormatError(f"config file not found: {path}") from e
    except tomllib.TOMLDecodeError as e:
        raise FileFormatError(f"{path.name}: not valid TOML: {e}") from e
    except (UnicodeDecodeError, IsADirectoryError) as e:
        raise FileFormatError(f"{path}: not a TOML text file ({type(e).__name__})") from e


def flatten_table(d: dict, prefix: str = ""):
    for k, v in d.items():
        p = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict) and not any("/" in kk for kk in v):
            yield from flatten_table(v, p)
        else:
            yield p, v
