"""Subcommands of ``ronaf`` beyond ``info``; each is (name, help, add_arguments, run)."""

from __future__ import annotations

import argparse


def _add_plan(p: argparse.ArgumentParser) -> None:
    from ronaf.compensation.cli import plan as plan_cli

    plan_cli.add_arguments(p)


def _run_plan(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli import plan as plan_cli

    return plan_cli.run(args)


def _add_calibrate(p: argparse.ArgumentParser) -> None:
    from ronaf.compensation.cli import calibrate as calibrate_cli

    calibrate_cli.add_arguments(p)


def _run_calibrate(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli import calibrate as calibrate_cli

    return calibrate_cli.run(args)


def _add_register(p: argparse.ArgumentParser) -> None:
    from ronaf.compensation.cli import register as register_cli

    register_cli.add_arguments(p)


def _run_register(args: argparse.Namespace) -> int:
    from ronaf.compensation.cli import register as register_cli

    return register_cli.run(args)


def _service(name: str):
    def add(p: argparse.ArgumentParser) -> None:
        from ronaf.compensation.cli import service as service_cli

        getattr(service_cli, f"add_{name}")(p)

    def run(args: argparse.Namespace) -> int:
        from ronaf.compensation.cli import service as service_cli

        return getattr(service_cli, f"run_{name}")(args)

    return add, run


COMMANDS: list = [
    ("plan", "plan a layered, concentric, force-limited, pre-compensated mill path for an implant shape", _add_plan, _run_plan),
    ("calibrate", "calibrate what compensation needs: stiffness, pivot (pointer or tool tip)", _add_calibrate, _run_calibrate),
    ("register", "rigid registration from paired points (writes X_WI for ronaf plan --placement)", _add_register, _run_register),
    ("router", "a zenoh router for multi-host use", *_service("router")),
    ("sim", "the simulated cell on zenoh (tracker, F/T, robot state), executing the setpoints it receives", *_service("sim")),
    ("serve", "the streamer: setpoints every cycle with online correction and safety, plan and run queryables", *_service("serve")),
    ("stream", "have the serving streamer execute a plan; shows progress, returns with the outcome", *_service("stream")),
    ("replay", "summarise (and re-publish) an MCAP recording of a run", *_service("replay")),
    ("dry-run", "calibrate, plan and stream four ways against the simulated arm; metrics and report", *_service("dry_run")),
]
