"""A command's config file, read and checked whole before the command does any work: an unknown
table (with the nearest known one), an unknown key, a value of the wrong type or out of range is
an error naming the file, the table, the key and the value."""

from __future__ import annotations

import difflib
from pathlib import Path

from ronaf.compensation.service.config import read_config as read_toml
from ronaf.models.errors import RonafValueError

TABLES = ("zenoh", "wire", "ros2", "realtime", "safety", "corrector", "breakthrough", "sim", "plan", "registration", "study")


def read_config(path: str | Path) -> dict:
    """The config file at ``path``, checked (``check_config``); errors name the file."""
    cfg = read_toml(path)
    try:
        check_config(cfg)
    except RonafValueError as e:
        raise RonafValueError(f"{path}: {e}") from None
    return cfg


def check_config(cfg: dict) -> None:
    """Every table of a config checked, whichever command reads it: an unknown table (with the
    nearest known one), an unknown key, a value of the wrong type or out of range is a
    RonafValueError naming the table, the key and the value. Only the modules of the tables present
    are imported."""
    for name, table in cfg.items():
        if name not in TABLES:
            near = difflib.get_close_matches(name, TABLES, n=1)
            hint = f"did you mean [{near[0]}]? " if near else ""
            raise RonafValueError(f"[{name}]: unknown table ({hint}known: {', '.join(f'[{t}]' for t in TABLES)})")
        if not isinstance(table, dict):
            raise RonafValueError(f"{name} = {table!r}: a table [{name}] expected")
    for names, check in ((("safety", "corrector", "breakthrough"), _check_corrector), (("plan",), _check_plan),
                         (("sim",), _check_sim), (("wire", "ros2"), _check_wire), (("realtime",), _check_realtime),
                         (("registration",), _check_registration)):
        present = [n for n in names if n in cfg]
        if not present:
            continue
        try:
            check(cfg)
        except RonafValueError as e:
            text = str(e)
            raise RonafValueError(text if text.startswith("[") else f"[{present[0]}]: {text}") from None


def _check_corrector(cfg: dict) -> None:
    from ronaf.compensation.online.tables import corrector_config

    corrector_config(cfg)


def _check_plan(cfg: dict) -> None:
    from ronaf.compensation.precomp.job import PlanJob

    PlanJob.from_options(dict(cfg["plan"]), "[plan]").params()


def _check_sim(cfg: dict) -> None:
    from ronaf.compensation.sim.simworld import world_params

    world_params(dict(cfg["sim"]))


def _check_registration(cfg: dict) -> None:
    from ronaf.compensation.dryrun.calibrate import TouchOptions

    TouchOptions.from_table(dict(cfg["registration"]))


def _check_wire(cfg: dict) -> None:
    from ronaf.compensation.service.profiles import WireProfile

    names = tuple(cfg.get("ros2", {}).get("joint_names") or ()) or tuple(f"joint{i}" for i in range(1, 7))
    WireProfile.from_config(cfg, joint_names=names)


def _check_realtime(cfg: dict) -> None:
    from ronaf.compensation.service.realtime import RealtimeSettings

    RealtimeSettings.from_table(dict(cfg["realtime"]))
