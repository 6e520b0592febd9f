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


# A process test's cell on a machine shared with other tests: the operator's heartbeat and the
# tracker's frames may come later than their defaults allow in a starved process (those limits
# themselves: test_faults.py and test_streamer.py), and the simulated robot's watchdog waits 25
# cycles, not 3.
BUSY_SAFETY = "\n[safety]\noperator_timeout_ms = 3000\ntracker_silent_cycles = 250\n"
BUSY_SIM = ("--hold-cycles", "25")


def busy_config(path, base=None):
    """A config file at ``path``: ``base``'s tables (a file, e.g. a role's [zenoh] table) and the
    [safety] table of a busy machine's cell; returns ``path``."""
    from pathlib import Path

    text = Path(base).read_text() if base is not None else ""
    Path(path).write_text(text + BUSY_SAFETY)
    return path


def wait_for_line(path, text: str, timeout: float) -> bool:
    """Wait until the log file ``path`` holds a line with ``text`` (a process's readiness: ronaf
    serve says "waiting for" once it takes plans, ronaf sim its banner once its session is open)."""
    from pathlib import Path

    return wait_for(lambda: Path(path).is_file() and text in Path(path).read_text(errors="replace"), timeout)


def end_processes(*procs, timeout: float = 20.0) -> list[int | None]:
    """Ctrl-C to each process, then SIGKILL to any still running after ``timeout`` s: none outlives
    its test, whatever the outcome. Returns their exit codes (None: had to be killed)."""
    import subprocess

    for p in procs:
        if p.poll() is None:
            p.send_signal(2)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)
            codes.append(None)
    return codes
