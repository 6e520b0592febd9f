"""ronaf: trajectory planning and deflection compensation for robotic bone milling.

The repository root is the ``ronaf`` package: ``ronaf.models`` (the physical world as pure models),
``ronaf.planner`` (implant shape to a timed mill path) and ``ronaf.compensation`` (calibration,
pre-compensation, online correction, streaming, the dry run and the ``ronaf`` command).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ronaf")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0.0.0+unknown"
