"""Subcommands of ``ronaf`` beyond ``info``; each is (name, help, add_arguments, run)."""

from __future__ import annotations

import argparse


def _add_plan(p: argparse.ArgumentParser) -> None:
    from compensation import plan_cli

    plan_cli.add_arguments(p)


def _run_plan(args: argparse.Namespace) -> int:
    from compensation import plan_cli

    return plan_cli.run(args)


def _add_calibrate(p: argparse.ArgumentParser) -> None:
    from compensation import calibrate_cli

    calibrate_cli.add_arguments(p)


def _run_calibrate(args: argparse.Namespace) -> int:
    from compensation import calibrate_cli

    return calibrate_cli.run(args)


def _add_register(p: argparse.ArgumentParser) -> None:
    from compensation import register_cli

    register_cli.add_arguments(p)


def _run_register(args: argparse.Namespace) -> int:
    from compensation import register_cli

    return register_cli.run(args)


COMMANDS: list = [
    ("plan", "plan a layered, concentric, force-limited, pre-compensated mill path for an implant shape", _add_plan, _run_plan),
    ("calibrate", "calibrate what compensation needs: stiffness, pivot (pointer or tool tip)", _add_calibrate, _run_calibrate),
    ("register", "rigid registration from paired points (writes X_WI for ronaf plan --placement)", _add_register, _run_register),
]
