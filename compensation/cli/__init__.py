"""The ``ronaf`` command: one registry (``registry``), a module per command; argparse stops here."""

from ronaf.compensation.cli.main import main

__all__ = ["main"]
