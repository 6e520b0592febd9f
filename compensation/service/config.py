"""zenoh sessions, the configuration from endpoints and a TOML file's [zenoh] table."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import zenoh

from ronaf.models.errors import FileFormatError, RonafValueError


def make_config(mode: str = "peer", listen: list[str] | tuple = (), connect: list[str] | tuple = (),
                config_file: str | Path | None = None, scouting: bool = False) -> zenoh.Config:
    """A zenoh config: explicit endpoints, multicast scouting off unless asked; a TOML file's
    ``[zenoh]`` table holds further zenoh settings as dotted JSON5 paths (TLS, authentication,
    access control), e.g. ``"transport/link/tls/root_ca_certificate" = "ca.pem"``."""
    if mode not in ("peer", "router", "client"):
        raise RonafValueError(f"zenoh mode must be peer, router or client, got {mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scouting)))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if config_file:
        table = read_config(config_file).get("zenoh", {})
        for path, value in flatten_table(table):
            cfg.insert_json5(path, json.dumps(value))
    return cfg


def read_config(path: str | Path) -> dict:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise FileFormatError(f"config file not found: {path}") from e
    except tomllib.TOMLDecodeError as e:
        raise FileFormatError(f"{path.name}: not valid TOML: {e}") from e


def flatten_table(d: dict, prefix: str = ""):
    for k, v in d.items():
        p = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict) and not any("/" in kk for kk in v):
            yield from flatten_table(v, p)
        else:
            yield p, v
