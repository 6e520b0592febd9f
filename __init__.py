"""ronaf: trajectory planning and deflection compensation for robotic bone milling.

The repository root is the ``ronaf`` package: ``ronaf.models`` (the physical world as pure models),
``ronaf.planner`` (implant shape to a timed mill path) and ``ronaf.compensation`` (calibration,
pre-compensation, online correction, streaming, the dry run and the ``ronaf`` command).
"""



def __getattr__(name: str) -> str:
    """``__version__``, read from the installed package's metadata when first asked for (reading it
    costs tens of milliseconds, which every command's start would pay)."""
    if name != "__version__":
        raise AttributeError(f"module 'ronaf' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("ronaf")
    except PackageNotFoundError:  # a source tree that is not installed
        v = "0.0.0+unknown"
    globals()["__version__"] = v
    return v
