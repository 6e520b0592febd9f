"""`ronaf plan` end to end: files, columns, units, and clear errors for bad shapes."""

import csv
import json

import numpy as np
import pytest

from ronaf.compensation.cli.main import main
from tests.planner import shapes


def read_csv(path):
    with open(path) as f:
        r = csv.DictReader(f)
        rows = list(r)
    return r.fieldnames, rows


@pytest.mark.slow
def test_plan_dummy_writes_plan_dir(tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["plan", "dummy", "--out", str(out)]) == 0
    names, rows = read_csv(out / "plan.csv")
    for col in "t,x,y,z,fx,fy,fz,v,kind,layer".split(","):
        assert col in names
    t = np.array([float(r["t"]) for r in rows])
    meta = json.loads((out / "plan.json").read_text())
    dt = meta["dt"]
    np.testing.assert_allclose(t, np.arange(len(t)) * dt, atol=1e-9)
    assert {r["kind"] for r in rows} <= {"plunge", "cut", "link", "retract"}
    assert sorted({int(r["layer"]) for r in rows}) == [0, 1, 2, 3]
    z = np.array([float(r["z"]) for r in rows])
    # deepest burr centre: 4 mm bed + 0.1 mm clearance, centre one radius above the floor
    assert abs(z.min() - (-4.1e-3 + 2.25e-3)) < 1e-6
    F = np.array([[float(r[k]) for k in ("fx", "fy", "fz")] for r in rows])
    assert np.linalg.norm(F, axis=1).max() <= meta["force_limit"] * 1.02
    # the limits it states are the defaults it was made with, and the planned path keeps them (finite
    # differences at dt, as plan.json reports them)
    from ronaf.planner.feeds import FeedParams
    from ronaf.planner.timing import TimingParams

    assert meta["limits"]["v_max"] == FeedParams().v_max and meta["limits"]["a_max"] == TimingParams().a_max
    assert meta["limits"]["j_max"] == TimingParams().j_max
    v = np.array([float(r["v"]) for r in rows])
    assert v.max() <= meta["limits"]["v_air"] * (1 + 1e-3)
    assert meta["cartesian"]["path"]["j_max"] <= 1.25 * meta["limits"]["j_max"]
    assert meta["units"]["length"] == "m"
    assert (out / "path.png").stat().st_size > 10_000


@pytest.mark.parametrize("dt", [0.002, 0.004])
def test_plan_csv_keeps_its_declared_cartesian_limits(tmp_path, dt):
    """By finite differences on plan.csv at the plan's dt: the planned burr centre keeps v_max in the
    cut rows and v_air in air moves, |a| within 1.1 a_max and |j| within 1.25 j_max (plan.json's
    limits); the command (x_cmd..) stays within the jerk bound plan.json states for it (the path's
    j_max plus the largest compliance times the smoothed force's third derivative)."""
    m = shapes.disc().mesh.copy()
    m.apply_scale(1e3)
    m.export(tmp_path / "disc.stl")
    out = tmp_path / "p"
    assert main(["plan", str(tmp_path / "disc.stl"), "--dt", str(dt), "--force-limit", "22", "--out",
                 str(out), "--no-picture"]) == 0
    names, rows = read_csv(out / "plan.csv")
    meta = json.loads((out / "plan.json").read_text())
    lim = meta["limits"]
    def col(*ks):
        return np.array([[float(r[k]) for k in ks] for r in rows])
    kind = np.array([r["kind"] for r in rows])
    for cols in (("x", "y", "z"), ("x_cmd", "y_cmd", "z_cmd")):
        P = col(*cols)
        v = np.linalg.norm(np.diff(P, axis=0), axis=1) / dt
        a = np.linalg.norm(np.diff(P, 2, axis=0), axis=1) / dt**2
        j = np.linalg.norm(np.diff(P, 3, axis=0), axis=1) / dt**3
        if cols[0] == "x":
            assert v[kind[1:] == "cut"].max() <= lim["v_max"] * (1 + 1e-3)
            assert v.max() <= lim["v_air"] * (1 + 1e-3)
            assert a.max() <= 1.1 * lim["a_max"] and j.max() <= 1.25 * lim["j_max"]
            assert meta["cartesian"]["path"]["j_max"] == pytest.approx(j.max(), rel=1e-3)
        else:
            bound = meta["cartesian"]["command"]["j_bound"]
            assert j.max() <= bound and bound < 1e4  # a finite bound that holds
            assert meta["cartesian"]["command"]["j_max"] == pytest.approx(j.max(), rel=1e-3)


def test_plan_reads_mesh_files_in_mm(tmp_path):
    mesh = shapes.disc().mesh.copy()
    mesh.apply_scale(1e3)
    f = tmp_path / "disc.ply"
    mesh.export(f)
    out = tmp_path / "p"
    assert main(["plan", str(f), "--out", str(out), "--no-picture", "--layer-depth", "1"]) == 0
    meta = json.loads((out / "plan.json").read_text())
    assert meta["path"]["layers"] == 2


@pytest.mark.parametrize("case, message", [
    ("missing", "not found"),
    ("metres_as_mm", "--units m"),
    ("open", "watertight"),
    ("above", "below the bone surface"),
])
def test_plan_refuses_bad_shapes(tmp_path, capsys, case, message):
    mesh = shapes.disc().mesh.copy()
    f = tmp_path / "shape.stl"
    if case == "metres_as_mm":
        mesh.export(f)  # metres, read as mm: 10 um across
    elif case == "open":
        m = mesh.copy()
        m.apply_scale(1e3)
        m.update_faces(np.arange(len(m.faces)) % 3 != 0)
        m.export(f)
    elif case == "above":
        m = mesh.copy()
        m.apply_scale(1e3)
        m.apply_translation([0, 0, 10.0])
        m.export(f)
    path = str(f) if case != "missing" else str(tmp_path / "nope.stl")
    assert main(["plan", path, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert not (tmp_path / "o" / "plan.csv").exists()
