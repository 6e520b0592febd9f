"""A reduced dry run (small bed, one layer) on a config that is not the default one."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ronaf.compensation.cli.main import main


pytestmark = pytest.mark.slow  # dry runs: seconds to tens of seconds each


def test_overcut_is_the_distance_to_the_planned_balls_not_to_the_grid():
    """A pass milled 0.03 mm sideways of its plan, a shallow groove 0.5 mm deep. The surface it
    leaves outside the planned groove lies, along the surface's normal, the shift times the normal's
    sideways part beyond it; that part is largest at the rim, sqrt(r^2 - (r - depth)^2) / r. On the
    stock's 0.1 mm grid alone the nearest planned column can be most of a cell away at a steep rim:
    an upper bound only."""
    from scipy.spatial import cKDTree

    from ronaf.compensation.dryrun.scoring import overcut_depth
    from ronaf.models.milling import HeightMap

    r, shift, depth = 2.25e-3, 0.03e-3, 0.5e-3
    xs = np.linspace(-2e-3, 2e-3, 81)
    planned_c = np.column_stack([xs, np.zeros_like(xs), np.full_like(xs, r - depth)])
    planned = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    milled = planned.copy()
    for c in planned_c:
        planned.cut_ball(c, r)
        milled.cut_ball(c + np.array([0.0, shift, 0.0]), r)
    exact = overcut_depth(planned, milled, centres=cKDTree(planned_c), r=r)
    expected = shift * np.sqrt(r * r - (r - depth) ** 2) / r  # 0.019 mm
    assert exact == pytest.approx(expected, abs=0.002e-3), (exact, expected)  # grid nodes miss the rim by < a cell
    assert overcut_depth(planned, milled) >= exact  # the grid's distance bounds it from above
    assert overcut_depth(planned, planned, centres=cKDTree(planned_c), r=r) == 0.0


def test_error_map_keeps_the_worst_error_of_each_cell():
    from ronaf.compensation.dryrun.report import error_grid

    lo, hi = np.array([0.0, 0.0]), np.array([0.3e-3, 0.2e-3])  # 3 x 2 cells of 0.1 mm
    p = np.array([[0.05e-3, 0.05e-3, 0], [0.06e-3, 0.02e-3, 0], [0.25e-3, 0.15e-3, 0], [0.5e-3, 0.05e-3, 0], [-1e-6, 0, 0]])
    G, extent = error_grid(p, np.array([0.2, 0.7, 0.1, 9.0, 9.0]), lo, hi)
    assert G.shape == (3, 2) and extent == pytest.approx([0.0, 0.3, 0.0, 0.2])
    assert G[0, 0] == 0.7 and G[2, 1] == 0.1  # the larger of the two in the first cell
    assert np.isnan(G).sum() == 4  # cells no point fell in; the two points outside are left out


def test_reduced_dry_run(tmp_path):
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2e-3, 4e-3, 4e-3, 128).translate((0, 0, -1e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "small.stl")
    (tmp_path / "dr.toml").write_text(
        "[sim]\nseed = 3\nforce_scale = 1.25\ncompliance_scale = 1.1\ntracker_noise_mm = 0.05\ndrift_mm = 0.1\ndrift_time_s = 20.0\n")
    out = tmp_path / "dr"
    assert main(["dry-run", str(tmp_path / "small.stl"), "--config", str(tmp_path / "dr.toml"), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["variants"]) == {"none", "paper", "precomp", "full"}
    V = m["variants"]
    for name, v in V.items():
        for k in ("max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm", "rms_tracking_error_mm",
                  "max_overcut_mm", "max_force_n", "milling_time_s", "deadline_misses", "sim_unsettled_pct"):
            assert np.isfinite(v[k])
        assert v["max_force_n"] > 5.0
        # the figures mean something only where the simulated contact solves its periods: its fixed
        # point settles in all but a few percent of them (0.1-5.3 % measured), the rest fall back on
        # the first pass
        assert 0.0 <= v["sim_unsettled_pct"] < 10.0, (name, v)
        # the paper's direct loop on the measured force may chase its own force into the limit;
        # then the service must have stopped it (feed hold, retract), never run on
        assert v["finished"] or (name == "paper" and v["final_state"] == "stopped"), (name, v)
    # uncompensated, 1.25x force on a 1.1x compliant arm: about 17 N on ~18 N/mm lateral and
    # ~50 N/mm axial stiffness push the burr well off the path (0.2-0.3 mm across it and up), and
    # always out of the bed: never deeper than planned
    assert V["none"]["max_error_mm"] > 0.15
    assert V["none"]["max_overcut_mm"] < 0.05
    # ... and behind the plan's setpoint along the feed, by the deflection under the feed force (5-10 N
    # on ~18 N/mm): the paper's measure, expected against actual position, counts that lag
    assert V["none"]["max_tracking_error_mm"] > 0.3, V["none"]
    # the pre-compensation leads along the feed by C F_pred: it takes most of that lag away
    for name in ("precomp", "full"):
        assert V[name]["rms_tracking_error_mm"] < 0.5 * V["none"]["rms_tracking_error_mm"], (name, V[name], V["none"])
    # compensation brings the burr closer to the plan on the whole and at its worst
    for name in ("precomp", "full"):
        assert V[name]["rms_error_mm"] < 0.9 * V["none"]["rms_error_mm"], (name, V[name], V["none"])
        assert V[name]["max_error_mm"] < V["none"]["max_error_mm"], (name, V[name], V["none"])
    # the accuracy goal for full: the burr centre within 0.1 mm of the plan wherever it is in
    # the bone (0.039 mm measured on this config, rms 0.015), and well inside the uncompensated error on the whole
    assert V["full"]["max_error_mm"] <= 0.1, V["full"]
    assert V["full"]["rms_error_mm"] < 0.5 * V["none"]["rms_error_mm"], (V["full"], V["none"])
    # the pre-compensation pushes the burr toward the wall and the floor; with the online correction
    # it must not go through by more than the 0.05 mm, half the margin below which a drilling
    # robot aborts (HEARO's 0.1 mm). 0.014 mm measured on this config; over seeds 1-3 of the same
    # config 0.005-0.014 mm (see the README)
    assert V["full"]["max_overcut_mm"] <= 0.05, V["full"]
    assert m["wall_time_s"] > 0 and m["sim_time_s"] > 3 * 20.0
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 4 and "max_overcut_mm" in html
    assert json.loads((out / "stiffness.json").read_text())["kq"] is not None


def test_realtime_dry_run_can_be_watched_from_another_session(tmp_path):
    """--realtime: wall-clock pace on a listening endpoint; a separate session sees the setpoints and
    the status while it runs, and the run still scores."""
    import socket
    import threading
    import time

    import manifold3d as m3
    import zenoh

    from ronaf.compensation.service.config import make_config
    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(0.5e-3, 2.5e-3, 2.5e-3, 64).translate((0, 0, -0.5e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "tiny.stl")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "rt"
    rc = []
    th = threading.Thread(target=lambda: rc.append(main(["dry-run", str(tmp_path / "tiny.stl"), "--variants", "none", "--realtime",
                                                        "--listen", endpoint, "--cell", "watch", "--out", str(out)])))
    th.start()
    seen = {"setpoint": 0, "status": 0}
    watcher = None
    try:
        t_end = time.monotonic() + 120
        while th.is_alive() and time.monotonic() < t_end and watcher is None:
            time.sleep(0.5)
            try:
                watcher = zenoh.open(make_config(connect=[endpoint]))
            except Exception:  # noqa: BLE001 - not listening yet (still calibrating)
                watcher = None
        assert watcher is not None
        subs = [watcher.declare_subscriber("ronaf/watch/robot/setpoint", lambda s: seen.__setitem__("setpoint", seen["setpoint"] + 1)),
                watcher.declare_subscriber("ronaf/watch/status", lambda s: seen.__setitem__("status", seen["status"] + 1))]
        th.join(timeout=180)
        for sub in subs:
            sub.undeclare()
    finally:
        if watcher is not None:
            watcher.close()
        th.join(timeout=60)
    assert rc == [0]
    m = json.loads((out / "metrics.json").read_text())
    run = m["variants"]["none"]
    assert run["finished"]
    # real time: simulated milling time and wall time of the streaming agree (a few seconds of
    # calibration and planning come on top of it)
    assert m["wall_time_s"] > run["milling_time_s"]
    assert seen["setpoint"] > 0.5 * run["milling_time_s"] / 0.004 and seen["status"] >= 1, seen


def _children(pid: int) -> set[int]:
    """Process ids whose parent is pid (from /proc)."""
    import os

    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.add(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killed_dry_run_leaves_no_worker_behind(tmp_path):
    """A dry run killed while its variants stream (SIGTERM, as a CI timeout or kill sends it) takes
    its worker processes with it; they do not mill on unseen for minutes."""
    import os
    import signal
    import subprocess
    import time

    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(1e-3, 4e-3, 4e-3, 64).translate((0, 0, -1e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "small.stl")
    proc = subprocess.Popen([sys.executable, "-m", "ronaf.compensation.cli.main", "dry-run", str(tmp_path / "small.stl"),
                             "--variants", "none,full", "--out", str(tmp_path / "dr")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=Path(__file__).parents[3])
    workers: set[int] = set()
    try:
        for line in proc.stdout:  # the variants stream in workers once this line is printed
            if line.startswith("streaming"):
                break
        time.sleep(1.0)
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers  # the two variants' processes (and multiprocessing's helpers)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and any(_alive(p) for p in workers):
            time.sleep(0.2)
        left = [p for p in workers if _alive(p)]
        assert not left, left
    finally:
        proc.kill()
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """True while pid runs (a zombie, finished but not yet reaped, does not count)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_corrector_settings_of_the_config_reach_the_variants():
    """The dry run's [corrector] and [safety] settings reach every variant it streams (they were read
    and then dropped before); each variant keeps what defines it."""
    from ronaf.compensation.cli.dryrun import variant_configs
    from ronaf.compensation.online.config import corrector_config
    from ronaf.models.stiffness import ToolDiagonal

    base = corrector_config({"corrector": {"along_feed_scale": "fast", "feed_override": False},
                             "safety": {"unloaded_margin_mm": 0.1}}, None)
    X = np.eye(4)
    cc = variant_configs(base, (17.5e3, 19.3e3, 86.7e3), X, X)
    assert all(c.feed_override is False and abs(c.limits.unloaded_margin - 0.1e-3) < 1e-15 for c in cc.values())
    assert cc["full"].along_feed_scale == "fast" and cc["full"].use_force and cc["full"].X_MT is X
    assert cc["full"].force_correction == "scale"  # the default, as the config leaves it
    assert not cc["none"].use_force and not cc["precomp"].use_force and cc["none"].X_MT is None and cc["precomp"].X_DI is None
    assert cc["paper"].force_correction == "measured" and isinstance(cc["paper"].model, ToolDiagonal) and cc["paper"].X_MT is None
