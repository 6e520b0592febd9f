"""The subcommands of ``ronaf`` beyond ``info``: (name, help, add_arguments, run) each, the module of
each imported only when the command is used, so that ``ronaf --help`` stays fast."""

from __future__ import annotations

import argparse
import importlib


def _lazy(module: str, add: str = "add_arguments", run: str = "run"):
    """(add_arguments, run) of ``ronaf.compensation.cli.<module>``, imported on first use."""
    def add_fn(p: argparse.ArgumentParser) -> None:
        getattr(importlib.import_module(f"ronaf.compensation.cli.{module}"), add)(p)

    def run_fn(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(f"ronaf.compensation.cli.{module}"), run)(args)

    return add_fn, run_fn


COMMANDS: list = [
    ("plan", "plan a layered, concentric, force-limited, pre-compensated mill path for an implant shape", *_lazy("plan")),
    ("calibrate", "calibrate what compensation needs: stiffness, pivot (pointer or tool tip, from a file or live), "
                  "assemble (the one file ronaf serve --calibration reads)", *_lazy("calibrate")),
    ("register", "rigid registration from paired points or live (patient X_DI and X_WI, robot-tracker X_WO)", *_lazy("register")),
    ("router", "a zenoh router for multi-host use", *_lazy("service", "add_router", "run_router")),
    ("certs", "a cell's certificates (mutual TLS) and each role's [zenoh] table with its access control", *_lazy("certs")),
    ("sim", "the simulated cell on zenoh (tracker, F/T, robot state), executing the setpoints it receives",
     *_lazy("service", "add_sim", "run_sim")),
    ("serve", "the streamer: setpoints every cycle with online correction and safety, plan and run queryables",
     *_lazy("service", "add_serve", "run_serve")),
    ("stream", "have the serving streamer execute a plan; shows progress, returns with the outcome",
     *_lazy("service", "add_stream", "run_stream")),
    ("ft", "F/T sensor drivers: ATI Net F/T (RDT over UDP) onto the F/T key or topic", *_lazy("drivers", "add_ft", "run_driver")),
    ("tracker", "tracker drivers: an OpenIGTLink server (PLUS) onto the tracker keys or topics",
     *_lazy("drivers", "add_tracker", "run_driver")),
    ("robot", "robot controller bridges: KUKA RSI (UDP, 4 ms) and Staubli's VAL3 ros_server (simple_message over TCP)",
     *_lazy("robots", "add_robot", "run_robot")),
    ("replay", "summarise (and re-publish) an MCAP recording of a run", *_lazy("recordings", "add_replay", "run_replay")),
    ("record", "recordings: repair one left by a recorder that was killed (ronaf record repair FILE.mcap)",
     *_lazy("recordings", "add_record", "run_record")),
    ("dry-run", "calibrate, plan and stream five ways against the simulated arm (one seed or several); metrics and report",
     *_lazy("dryrun")),
    ("study", "the dry run over many seeds and a grid of settings on dask.distributed; a table, bounded overcut rates",
     *_lazy("study")),
]
