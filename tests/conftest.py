"""Fixtures shared across the test packages."""

import os

import pytest

from ronaf.compensation.cli import main
from tests.planner import shapes


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: a worker per core this process may run on, at most four (each holds the compiled
    kernels and a few plans, ~1 GB)."""
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


@pytest.fixture(scope="session")
def disc_stl(tmp_path_factory):
    """The test disc (tests/planner/shapes.py: 4 mm radius, 1 mm deep) as an STL file in mm."""
    d = tmp_path_factory.mktemp("disc")
    m = shapes.disc().mesh.copy()
    m.apply_scale(1e3)
    m.export(d / "disc.stl")
    return d / "disc.stl"


@pytest.fixture(scope="session")
def disc_plan_dir(disc_stl):
    """``ronaf plan`` of the disc with every default: the plan directory (read it, never write it)."""
    out = disc_stl.parent / "plan"
    assert main(["plan", str(disc_stl), "--out", str(out), "--no-picture"]) == 0
    return out
