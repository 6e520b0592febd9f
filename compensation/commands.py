"""Subcommands of ``ronaf`` beyond ``info``; each is (name, help, add_arguments, run)."""

from __future__ import annotations

COMMANDS: list = []
