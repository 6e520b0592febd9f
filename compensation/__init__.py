"""Calibration, identification, pre-compensation, online correction, streaming and the CLI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ronaf")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
