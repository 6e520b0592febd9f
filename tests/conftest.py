"""Fixtures shared across the test packages."""

import os

import pytest

from ronaf.compensation.cli import main
from tests.planner import shapes


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: a worker per core this process may run on, at most four (each holds the compiled
    kernels and a few plans, ~1 GB)."""
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def pytest_configure(config) -> None:
    """Before the workers start (in the controlling process only): the kernels compiled once into
    the cache where they are not there yet (a fresh install or an edited kernel: about two minutes),
    so that no worker, and no `ronaf serve` or `ronaf sim` a test starts, compiles them while the
    others do (on two cores three compiles at once can outlast a test's wait for a process to come
    up)."""
    if hasattr(config, "workerinput"):
        return
    from ronaf.compensation.dryrun.runner import _KERNELS
    from ronaf.models.jit import cached

    cached(_KERNELS + ("ronaf.compensation.online.corrector", "ronaf.compensation.sim.simnode"),
           lambda line: print(f"pytest: {line}", flush=True))


EXIT_GRACE_S = 60.0  # s after the session's end before a process that cannot exit is ended


def pytest_sessionfinish(session, exitstatus) -> None:
    """A run never hangs past its summary: a thread some test left behind (a client spinning on a
    half-closed socket, a non-daemon thread of a library) would keep the interpreter from exiting;
    a daemon timer ends the process with pytest's exit status if it has not exited by then."""
    import threading

    def _end() -> None:
        print(f"\npytest: the process did not exit within {EXIT_GRACE_S:.0f} s of the session's end "
              f"(threads left: {[t.name for t in threading.enumerate() if t is not threading.current_thread()]}); ending it",
              flush=True)
        os._exit(int(exitstatus))

    t = threading.Timer(EXIT_GRACE_S, _end)
    t.daemon = True
    t.start()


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
