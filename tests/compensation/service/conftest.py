"""Fixtures of the service tests: a free loopback port, and the test disc's plans."""

import socket
import time

import pytest


def wait_for(pred, timeout: float) -> bool:
    """Poll ``pred()`` until it holds (True) or ``timeout`` s of wall time have passed (False)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def plans(tmp_path_factory, disc_stl, disc_plan_dir):
    """plans / "disc.stl": the disc; plans / "full": its plan; plans / "short": the plan's first 4 s
    (1000 setpoints)."""
    import shutil

    d = tmp_path_factory.mktemp("svc")
    shutil.copy(disc_stl, d / "disc.stl")
    shutil.copytree(disc_plan_dir, d / "full")
    short = d / "short"
    short.mkdir()
    for f in ("plan.csv", "joints.csv"):  # the first 4 s (1000 setpoints + header)
        lines = (d / "full" / f).read_text().splitlines()[:1001]
        (short / f).write_text("\n".join(lines) + "\n")
    (short / "plan.json").write_text((d / "full" / "plan.json").read_text())
    return d
