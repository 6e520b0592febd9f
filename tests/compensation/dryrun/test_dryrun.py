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


def test_overcut_is_told_apart_on_the_floor_and_on_the_walls():
    """A groove milled 0.04 mm too deep: its floor is overcut by that much and its walls, whose
    normal turns sideways, by the shift times the normal's downward part (less); the same groove
    milled 0.03 mm sideways overcuts its walls by the shift times the rim's sideways part
    (``test_overcut_is_the_distance_...``) and its floor by at most the shift times the sideways part
    of a normal 30 degrees from straight down (the floor's edge)."""
    from scipy.spatial import cKDTree

    from ronaf.compensation.dryrun.scoring import overcut_by_region, overcut_depth
    from ronaf.models.milling import HeightMap

    r, depth = 2.25e-3, 1.0e-3
    xs = np.linspace(-2e-3, 2e-3, 81)
    planned_c = np.column_stack([xs, np.zeros_like(xs), np.full_like(xs, r - depth)])
    tree = cKDTree(planned_c)
    planned = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    for c in planned_c:
        planned.cut_ball(c, r)
    for move, floor in (((0.0, 0.0, -0.04e-3), 0.04e-3), ((0.0, 0.03e-3, 0.0), 0.03e-3 * np.sin(np.radians(30.0)))):
        milled = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
        for c in planned_c:
            milled.cut_ball(c + np.array(move), r)
        got = overcut_by_region(planned, milled, tree, r)
        whole = overcut_depth(planned, milled, centres=tree, r=r)
        assert max(got["floor"], got["walls"]) == pytest.approx(whole, abs=1e-12)  # the same measure, split
        assert got["floor"] == pytest.approx(floor, abs=0.002e-3), got
        if move[2] < 0:
            assert got["walls"] < got["floor"]
        else:
            rim = 0.03e-3 * np.sqrt(r * r - (r - depth) ** 2) / r
            assert got["walls"] == pytest.approx(rim, abs=0.003e-3), (got, rim)


@pytest.mark.slow
def test_a_lead_that_fades_where_the_force_falls_overcuts_less(tmp_path):
    """A bed of two layers (3.5 mm radius, 2 mm deep) on the realistic world: its rings break out
    into the cavity the rings before milled and its second layer's end in the first one's. With the
    pre-compensation's lead fading ahead of where the predicted force falls (``lead_fade``, the
    default), ``precomp`` cuts less far past the bed than with a lead held to the end, and its largest
    error does not grow by more than 0.02 mm. Seed 1: 0.023 against 0.038 mm; over seeds 0-4 the
    ratio was 0.22-0.94 (median 0.59), the largest error -0.00 to +0.03 mm."""
    import manifold3d as m3

    from ronaf.compensation.dryrun.seed import DryRunOptions, plan_full, prepare, score_variant, stream_only
    from ronaf.compensation.sim.simworld import world_params
    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2e-3, 3.5e-3, 3.5e-3, 96).translate((0, 0, -2e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "deep.stl")
    opts = DryRunOptions(str(tmp_path / "deep.stl"), variants=("precomp",), jobs=1)
    world = world_params({"world": "realistic", "seed": 1})
    prep = prepare(opts, {}, world, tmp_path / "faded")
    faded = score_variant(stream_only("precomp", prep, world, opts), prep, world)
    prep.plans["full"] = plan_full(opts, {"plan": {"lead_fade": 0.0}}, prep, tmp_path / "faded")  # in its place
    held = score_variant(stream_only("precomp", prep, world, opts), prep, world)
    assert faded["finished"] and held["finished"]
    assert faded["max_overcut_mm"] < 0.8 * held["max_overcut_mm"], (faded["max_overcut_mm"], held["max_overcut_mm"])
    assert faded["max_error_mm"] < held["max_error_mm"] + 0.02, (faded["max_error_mm"], held["max_error_mm"])


def test_error_map_keeps_the_worst_error_of_each_cell():
    from ronaf.compensation.dryrun.report import error_grid

    lo, hi = np.array([0.0, 0.0]), np.array([0.3e-3, 0.2e-3])  # 3 x 2 cells of 0.1 mm
    p = np.array([[0.05e-3, 0.05e-3, 0], [0.06e-3, 0.02e-3, 0], [0.25e-3, 0.15e-3, 0], [0.5e-3, 0.05e-3, 0], [-1e-6, 0, 0]])
    G, extent = error_grid(p, np.array([0.2, 0.7, 0.1, 9.0, 9.0]), lo, hi)
    assert G.shape == (3, 2) and extent == pytest.approx([0.0, 0.3, 0.0, 0.2])
    assert G[0, 0] == 0.7 and G[2, 1] == 0.1  # the larger of the two in the first cell
    assert np.isnan(G).sum() == 4  # cells no point fell in; the two points outside are left out


def _small_bed(tmp_path, radius=4e-3, name="small.stl"):
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(2e-3, radius, radius, 128).translate((0, 0, -1e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / name)
    return tmp_path / name


METRICS = ("max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm", "rms_tracking_error_mm",
           "max_overcut_mm", "anatomical_max_error_mm", "anatomical_rms_error_mm", "anatomical_max_overcut_mm",
           "max_force_n", "milling_time_s", "deadline_misses", "sim_unsettled_pct")


def test_reduced_dry_run(tmp_path):
    """The realistic world (an uncalibrated arm, a compliance and a cutting law of their own, sensors
    with their datasheet errors) on a small bed: every variant, the goals it can judge."""
    small = _small_bed(tmp_path)
    (tmp_path / "dr.toml").write_text("[sim]\nworld = \"realistic\"\nseed = 3\ndrift_mm = 0.1\ndrift_time_s = 20.0\n"
                                      "[breakthrough]\nenabled = true\n")
    out = tmp_path / "dr"
    assert main(["dry-run", str(small), "--config", str(tmp_path / "dr.toml"), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["variants"]) == {"none", "paper", "paper-tip", "precomp", "full"}
    assert m["world"]["world"] == "realistic" and m["seed"] == 3
    V = m["variants"]
    for name, v in V.items():
        for k in METRICS:
            assert np.isfinite(v[k]), (name, k)
        assert v["max_force_n"] > 5.0
        # the figures mean something only where the simulated contact solves its periods: its fixed
        # point settles in most of them, the rest fall back on the first pass (0.5-6 % without an
        # online loop, 7-12 % with full's lateral loop on the dummy and the test bed; not so in a
        # runaway into the force limit, which the stream stops)
        assert not v["finished"] or 0.0 <= v["sim_unsettled_pct"] < 20.0, (name, v)
        # every variant at the stream's own safety defaults finishes; paper-tip at the gain its rule
        # gives (gain x lambda_max <= 0.5, docs/SIMULATOR.md) as well
        assert v["finished"], (name, v)
        # no thin spot, the skull's inner surface 6 mm under a 1 mm bed: nothing to detect. Not so for
        # paper-tip: its measured-force loop moves the burr against the force it measures, so the force
        # lags the plan's prediction more than it does in ronaf's variants, which reads as softer bone
        assert v["breakthrough_mm"] == 0.0, (name, v)
        assert name == "paper-tip" or v["false_alarms"] == v["detections"] == 0, (name, v)
    # the dry run ran ronaf serve's safety defaults, and says so
    assert m["safety"]["envelope_margin_mm"] == pytest.approx(0.5) and m["safety"]["force_limit"] == pytest.approx(35.0)
    assert 0 < m["paper_tip"]["gain"] * m["paper_tip"]["lambda_max"] <= 0.5 + 1e-9 and m["paper_tip"]["gain"] <= 1.0
    # the paper corrects the estimate only: its own stream moves as none's (within the envelope's
    # expectation, which reads the paper's model), with a map of its own
    assert V["paper"]["max_tracking_error_mm"] == pytest.approx(V["none"]["max_tracking_error_mm"], rel=0.05)
    assert (out / "maps" / "paper.npz").is_file() and (out / "traces" / "paper.npz").is_file()
    # uncompensated the burr lags its setpoint by the deflection along the feed: the paper's measure
    # (> 0.3 mm, the goal; 0.45-0.73 mm over seeds 1-5 of the example bed)
    assert V["none"]["max_tracking_error_mm"] > 0.3, V["none"]
    # the pre-compensation leads along the feed by C F_pred: it takes most of that lag away
    for name in ("precomp", "full"):
        assert V[name]["rms_tracking_error_mm"] < 0.6 * V["none"]["rms_tracking_error_mm"], (name, V[name], V["none"])
    # compensation brings the burr closer to the plan on the whole and at its worst, full most
    for name in ("precomp", "full"):
        assert V[name]["rms_error_mm"] < 0.9 * V["none"]["rms_error_mm"], (name, V[name], V["none"])
        assert V[name]["max_error_mm"] < V["none"]["max_error_mm"], (name, V[name], V["none"])
    assert V["full"]["rms_error_mm"] < 0.6 * V["none"]["rms_error_mm"], (V["full"], V["none"])
    # full within 0.25 mm of the plan at its worst (0.104 mm measured on this seed; on the example
    # test bed 0.085 mm median over seeds 1-5), and its overcut toward the dura within a fifth of the
    # stream's default 0.5 mm envelope margin (0.087 mm here: the 0.05 mm goal is missed on
    # this seed, see the README)
    assert V["full"]["max_error_mm"] < 0.25, V["full"]
    assert V["full"]["max_overcut_mm"] < 0.2, V["full"]
    # the local map, from what the cell measured, against the true milled surface: within the
    # 0.05 mm rms the paper's local navigation needs (0.02 mm here)
    assert V["full"]["map_rms_error_mm"] < 0.05, V["full"]
    assert (out / "maps" / "full.npz").is_file() and (out / "maps" / "full.png").is_file()
    # the registration: the FLE makes the landmarks' FRE 0.2-0.5 mm, and the true TRE is what it is
    cal = m["calibration"]
    assert 0.1 < cal["patient_fre_mm"] < 0.8 and cal["patient_true_tre_mm"] > 0.0
    assert cal["stiffness_model"] in ("joint", "matrix")
    # the estimators on the same measured force: ronaf's model leaves less than the paper's diagonal
    e = m["estimator"]
    assert e["ronaf"]["rms_mm"] < 0.7 * e["paper"]["rms_mm"] < e["uncorrected"]["rms_mm"], e
    assert {g["goal"] for g in m["goals"]} >= {"full: anatomical overcut toward the dura [mm]",
                                               "full: max anatomical error [mm]",
                                               "none: max tracking error [mm]"}
    html = (out / "report.html").read_text()
    # the error budget: the registration's error at the bed is the true TRE, and no estimate swapped
    # for the truth adds more than all of it; with the tracker loop (full) the anatomical error is at
    # most the sum of its two terms: the distance to the true path is 1-Lipschitz, so at each cycle
    # it is at most the registration's at the nearest registered centre plus the error as registered
    # (the rms of the registration's is taken over the planned centres, the others over the cycles in
    # the bone: 0.05 mm for that difference of weights)
    reg = m["registration_budget"]
    b = m["budget"]["full"]
    assert b["anatomical_rms_mm"] <= b["registration_rms_mm"] + b["compensation_rms_mm"] + 0.05, b
    assert reg["at_bed_mm"] == pytest.approx(cal["patient_true_tre_mm"], rel=1e-9)
    assert all(reg[k] <= reg["at_bed_mm"] + 1e-9 for k in ("tool_calibration_mm", "patient_registration_mm", "tracker_mm")), reg
    assert html.count("data:image/png;base64,") == 6 and "Verdict" in html and "anatomical" in html and "local map" in html
    assert json.loads((out / "stiffness.json").read_text())["model"] == cal["stiffness_model"]


def test_a_thin_spot_is_detected_and_the_rest_of_the_bed_is_milled(tmp_path):
    """A thin spot under the bed's centre, its inner surface 0.4 mm above the planned floor (the
    planner does not know it): the burr's plunge meets soft tissue, the detector fires, the stream
    retracts and pauses, the operator resumes, and the plan goes on with the region lifted over."""
    small = _small_bed(tmp_path)
    (tmp_path / "spot.toml").write_text("[sim]\nworld = \"realistic\"\nseed = 0\nthin_spots = [[0.0, 0.0, 2.0, 0.6]]\n"
                                        "[breakthrough]\nenabled = true\n")
    out = tmp_path / "dr"
    assert main(["dry-run", str(small), "--variants", "full", "--config", str(tmp_path / "spot.toml"), "--out", str(out)]) == 0
    v = json.loads((out / "metrics.json").read_text())["variants"]["full"]
    assert v["breakthrough_detected"] and v["false_alarms"] == 0 and v["resumes"] == v["detections"] >= 1, v
    assert v["finished"], v  # the rest of the bed is milled
    # the breach stays inside the spot (4 mm across; 8.1 mm^2 on this seed, 9.0 with the detector
    # off), and the burr no deeper than the floor's 0.4 mm plus the plunge's overshoot (0.47 mm
    # here, 0.62 with the detector off). That it is not caught sooner is the force's limit: the
    # material index falls below the diploe's only once most of the burr's cut is soft
    assert v["breached_area_mm2"] < np.pi * 2.0**2, v
    assert 0.0 < v["breakthrough_mm"] < 0.8 and v["penetration_at_detection_mm"] <= v["breakthrough_mm"], v
    assert v["map_rms_error_mm"] < 0.05, v
    m = np.load(out / "maps" / "full.npz")
    assert m["breach"].any() and len(m["breaches"]) == v["detections"]
    x, y, z, radius = m["breaches"][0]
    assert np.hypot(x, y) < 2.0e-3 and -1.3e-3 < z < -0.5e-3, m["breaches"]  # where the plunge met the soft tissue


def test_seeds_report_spreads_and_a_new_run_replaces_the_old(tmp_path):
    """--seeds 2 on a subset of the variants: each seed's results under seed-N/, the summary's
    median and worst per metric; then one seed into the same directory replaces it whole; a
    directory of someone else's files is refused."""
    small = _small_bed(tmp_path, radius=2.5e-3, name="tiny.stl")
    out = tmp_path / "dr"
    (tmp_path / "bt.toml").write_text("[breakthrough]\nenabled = true\n")
    assert main(["dry-run", str(small), "--variants", "full,none", "--seeds", "2", "--seed", "4", "--out", str(out),
                 "--config", str(tmp_path / "bt.toml")]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["seeds"] == [4, 5] and set(m["spread"]) == {"none", "full"}
    for s in (4, 5):  # the realistic world without a thin spot: no false alarm on either seed
        v = json.loads((out / f"seed-{s}" / "metrics.json").read_text())["variants"]
        assert v["full"]["false_alarms"] == 0 and v["none"]["false_alarms"] == 0, v
    per = [json.loads((out / f"seed-{s}" / "metrics.json").read_text()) for s in (4, 5)]
    for name in ("none", "full"):
        vals = [p["variants"][name]["max_error_mm"] for p in per]
        assert m["spread"][name]["max_error_mm"]["worst"] == max(vals) >= m["spread"][name]["max_error_mm"]["p95"]
        assert m["spread"][name]["max_error_mm"]["median"] == pytest.approx(np.median(vals))
    assert (out / "report.html").exists() and (out / "seed-5" / "report.html").exists()
    assert "median / p95 / worst" in (out / "report.html").read_text()
    assert main(["dry-run", str(small), "--variants", "none", "--out", str(out)]) == 0
    assert not (out / "seed-4").exists() and sorted(p.name for p in (out / "traces").iterdir()) == ["none.npz"]
    one = json.loads((out / "metrics.json").read_text())
    assert set(one["variants"]) == {"none"} and (out / "report.html").exists()
    assert not list(tmp_path.glob(".dr.*"))  # no staging directory left behind
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("keep me")
    assert main(["dry-run", str(small), "--variants", "none", "--out", str(theirs)]) == 2
    assert (theirs / "notes.txt").read_text() == "keep me"


def _tiny_disc_and_port(tmp_path) -> int:
    """tmp_path / "tiny.stl" (a disc 5 mm across, 0.5 mm deep, in mm) and a free loopback port."""
    import socket

    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(0.5e-3, 2.5e-3, 2.5e-3, 64).translate((0, 0, -0.5e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "tiny.stl")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("wire", ["ronaf", "ros2"])
def test_realtime_dry_run_can_be_watched_from_another_session(tmp_path, wire):
    """--realtime: wall-clock pace on a listening endpoint; a separate session sees the setpoints and
    the status while it runs (ronaf's keys, or the ROS 2 topics with --wire ros2), and the run still
    scores. On ronaf's wire the cell is secured as docs/SECURITY.md sets it up: mutual TLS, the
    streamer's default-deny policy, the watcher with the operator's certificate."""
    import threading
    import time

    import zenoh

    from ronaf.compensation.service.config import make_config

    port = _tiny_disc_and_port(tmp_path)
    endpoint = f"tcp/127.0.0.1:{port}"
    extra, watch_cfg = [], None
    if wire == "ronaf":
        assert main(["certs", "init", str(tmp_path / "pki"), "--cell", "watch"]) == 0
        for role in ("streamer", "operator"):
            assert main(["certs", "config", str(tmp_path / "pki"), "--role", role, "--out", str(tmp_path / f"{role}.toml")]) == 0
        endpoint, watch_cfg = f"tls/localhost:{port}", tmp_path / "operator.toml"
        extra = ["--config", str(tmp_path / "streamer.toml")]
    out = tmp_path / "rt"
    rc = []
    args = ["dry-run", str(tmp_path / "tiny.stl"), "--variants", "none", "--realtime", "--listen", endpoint, "--cell", "watch",
            "--out", str(out), "--wire", wire] + extra
    keys = ("ronaf/watch/robot/setpoint", "ronaf/watch/status", "ronaf/watch/map") if wire == "ronaf" else \
        ("0/forward_position_controller/commands/std_msgs::msg::dds_::Float64MultiArray_/*", "0/diagnostics/*/*",
         "0/ronaf/map/sensor_msgs::msg::dds_::PointCloud2_/*")
    th = threading.Thread(target=lambda: rc.append(main(args)))
    th.start()
    seen = {"setpoint": 0, "status": 0}
    map_z = []  # the milled surface's heights the map updates carry (m, I)

    def on_map(sample) -> None:
        from ronaf.compensation.service import wire as ronaf_wire
        from ronaf.compensation.service.ros2 import codec as ros2_codec

        data = sample.payload.to_bytes()
        pts = ronaf_wire.decode(data).points if wire == "ronaf" else ros2_codec.decode_map(data)
        map_z.extend(pts[:, 2].tolist())

    watcher = None
    try:
        t_end = time.monotonic() + 120
        while th.is_alive() and time.monotonic() < t_end and watcher is None:
            time.sleep(0.5)
            try:
                watcher = zenoh.open(make_config(connect=[endpoint], config_file=watch_cfg))
            except Exception:  # noqa: BLE001 - not listening yet (still calibrating)
                watcher = None
        assert watcher is not None
        subs = [watcher.declare_subscriber(keys[0], lambda s: seen.__setitem__("setpoint", seen["setpoint"] + 1)),
                watcher.declare_subscriber(keys[1], lambda s: seen.__setitem__("status", seen["status"] + 1)),
                watcher.declare_subscriber(keys[2], on_map)]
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
    # at wall-clock pace on a machine busy beyond its cores a sample can come 100 ms late: then the
    # stream pauses, naming the stale input, as it would on the real cell (and keeps what it milled)
    assert run["finished"] or run["stop_reason"] in ("robot_stale", "ft_stale_feed_hold", "tracker_silent"), run["stop_reason"]
    # real time: simulated milling time and wall time of the streaming agree (a few seconds of
    # calibration and planning come on top of it)
    assert m["wall_time_s"] > run["milling_time_s"] > 0.5
    assert seen["setpoint"] > 0.5 * run["milling_time_s"] / 0.004 and seen["status"] >= 1, seen
    # the local map arrives live: the milled surface, down to about the bed's 0.5 mm (the burr's
    # deflection and the registration move it by a tenth or two) when the run milled it all
    assert map_z and max(map_z) <= 0.0 and min(map_z) > -0.8e-3, (len(map_z), min(map_z, default=None))
    assert not run["finished"] or min(map_z) < -0.3e-3, min(map_z)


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
        assert not list(tmp_path.glob(".dr.*")) and not (tmp_path / "dr").exists()  # nothing half-written left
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
    """The dry run's [corrector] and [safety] settings reach every variant it streams; each variant
    keeps what defines it."""
    from ronaf.compensation.dryrun.seed import variant_configs
    from ronaf.compensation.online.tables import corrector_config
    from ronaf.models.stiffness import ToolDiagonal

    base = corrector_config({"corrector": {"along_feed_scale": "fast", "feed_override": False},
                             "safety": {"unloaded_margin_mm": 0.1}}, None)
    X = np.eye(4)
    cc = variant_configs(base, (17.5e3, 19.3e3, 86.7e3), X, X, 0.37)
    assert set(cc) == {"none", "paper", "paper-tip", "paper-tip-raw", "precomp", "full"}
    assert all(c.feed_override is False and abs(c.limits.unloaded_margin - 0.1e-3) < 1e-15 for c in cc.values())
    assert cc["full"].along_feed_scale == "fast" and cc["full"].use_force and cc["full"].X_MT is X
    assert cc["full"].force_correction == "scale"  # the default, as the config leaves it
    for name in ("none", "paper", "precomp"):
        assert not cc[name].use_force and cc[name].X_MT is None and cc[name].X_DI is None
    tip = cc["paper-tip"]
    assert tip.force_correction == "measured" and isinstance(tip.model, ToolDiagonal) and tip.X_MT is None
    assert tip.measured_gain == 0.37 and cc["paper-tip-raw"].measured_gain == 1.0  # the stable gain; the paper's
    assert isinstance(cc["paper"].model, ToolDiagonal) and not cc["paper"].use_force  # the paper's estimate, no tip correction
    # the paper's next step with full's filters and release
    assert tip.force_filter_s == cc["full"].force_filter_s and tip.release_factor == cc["full"].release_factor


def test_paper_tip_runs_at_the_gain_its_rule_gives():
    """stable_tip_gain: the largest generalized eigenvalue of the paper's compliance over the
    identified one at the first cutting pose, and the gain that keeps their product at 0.5 (at most 1)."""
    from types import SimpleNamespace

    from ronaf.compensation.dryrun.seed import stable_tip_gain
    from ronaf.models.robot import Robot
    from ronaf.models.stiffness import Scaled, ToolDiagonal

    robot = Robot()
    k = (17.5e3, 19.3e3, 86.7e3)
    q = np.tile(robot.nominal_q, (4, 1))
    plan = SimpleNamespace(p_I=np.array([[0, 0, 5e-3], [0, 0, 1e-3], [0, 0, 1e-3], [0, 0, 5e-3]]), q=q, tool_radius=2.25e-3)
    gain, lam = stable_tip_gain(k, ToolDiagonal(k), plan, robot)
    assert lam == pytest.approx(1.0, rel=1e-9) and gain == pytest.approx(0.5, rel=1e-9)
    gain, lam = stable_tip_gain(k, Scaled(ToolDiagonal(k), 0.5), plan, robot)  # the arm half as compliant as the paper's model
    assert lam == pytest.approx(2.0, rel=1e-9) and gain == pytest.approx(0.25, rel=1e-9)
    gain, lam = stable_tip_gain(k, Scaled(ToolDiagonal(k), 4.0), plan, robot)
    assert lam == pytest.approx(0.25, rel=1e-9) and gain == 1.0  # never above the paper's own gain


def test_a_goal_is_judged_on_the_figure_as_printed():
    """0.0304 prints as 0.030 and meets "<= 0.03"; 0.0306 prints as 0.031 and misses it."""
    from ronaf.compensation.dryrun.goals import judge

    def verdict(rms: float) -> bool:
        m = {"variants": {"full": {"rms_error_mm": rms}}}
        return next(g for g in judge(m) if g["goal"] == "full: rms compensation error [mm]")["passed"]

    assert verdict(0.0304) and not verdict(0.0306)


def test_a_stopped_variant_says_the_check_that_stopped_it():
    """stop_said: the event after the stream last left running (the check, its value, its limit),
    not the retract's end that followed; nothing for a run that finished."""
    from types import SimpleNamespace

    from ronaf.compensation.dryrun.seed import stop_said
    from ronaf.compensation.online.messages import State
    from ronaf.compensation.online.safety import Reason

    events = [(0.0, State.RUNNING, Reason.STARTED, "started"),
              (3.0, State.FEED_HOLD, Reason.FT_STALE_HOLD, "F/T 22 ms old"), (3.1, State.RUNNING, Reason.NONE, "fresh again"),
              (7.2, State.FEED_HOLD, Reason.FORCE_LIMIT, "|F| 35.3 N above 35 N: feed hold, then retract"),
              (7.3, State.RETRACT, Reason.FORCE_LIMIT, "retracting"), (8.3, State.STOPPED, Reason.RETRACTED, "retracted 5 mm")]
    assert stop_said(SimpleNamespace(finished=False, events=events)) == "|F| 35.3 N above 35 N: feed hold, then retract"
    assert stop_said(SimpleNamespace(finished=True, events=events)) == ""


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["rsi", "staubli"])
def test_a_realtime_dry_run_behind_a_controller_mills_as_the_lockstep_does(tmp_path, robot):
    """--realtime --robot: the simulated cell plays a KUKA RSI controller (telegrams over UDP) or a
    Staubli VAL3 server (simple_message over TCP) with ronaf's bridge in front of it; the run mills the
    bed as the lockstep run of the same seed does: its rms error within what the chain's latency moves
    the burr (0.03 mm: one and a half 4 ms cycles at the plan's top feed of 5 mm/s; a bed left
    unmilled is off by its depth, 0.5 mm), its largest error and overcut within the stream's envelope
    (0.5 mm; a machine shared with the suite can stop the arm for a moment, and a stop leaves a mark)."""



    port = _tiny_disc_and_port(tmp_path)
    base = ["dry-run", str(tmp_path / "tiny.stl"), "--variants", "full", "--jobs", "1"]
    assert main(base + ["--out", str(tmp_path / "lock")]) == 0
    assert main(base + ["--realtime", "--robot", robot, "--listen", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path / "rt")]) == 0
    lock = json.loads((tmp_path / "lock" / "metrics.json").read_text())["variants"]["full"]
    rt = json.loads((tmp_path / "rt" / "metrics.json").read_text())["variants"]["full"]
    # a machine busy beyond its cores may pause the run for a stale input, as the real cell would
    assert rt["finished"] or rt["stop_reason"] in ("robot_stale", "ft_stale_feed_hold", "tracker_silent"), rt["stop_reason"]
    if rt["finished"]:
        assert abs(rt["rms_error_mm"] - lock["rms_error_mm"]) < 0.03, (rt["rms_error_mm"], lock["rms_error_mm"])
        assert rt["max_error_mm"] < 0.5 and rt["max_overcut_mm"] < 0.5, (rt["max_error_mm"], rt["max_overcut_mm"])
