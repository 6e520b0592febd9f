"""`ronaf calibrate stiffness` and `ronaf plan --compensation/--stiffness/--placement` end to end:
the joints.csv of a plan, run on the simulated arm under the predicted forces, lands the burr on
the planned path."""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ronaf.compensation.cli.main import main
from ronaf.compensation.sim.cell import ForceProfile, SimCell
from ronaf.models.robot import Robot, make_pose, rot_z
from ronaf.models.stiffness import PAPER_K, JointStiffness
from tests.planner import shapes

EXAMPLE_PUSH = Path(__file__).resolve().parents[3] / "examples" / "push_experiment.csv"


def load(path):
    with open(path) as f:
        r = csv.DictReader(f)
        rows = list(r)
    return {k: np.array([row[k] for row in rows]) for k in r.fieldnames}


@pytest.fixture(scope="module")
def disc_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("shape")
    m = shapes.disc().mesh.copy()
    m.apply_scale(1e3)
    f = d / "disc.stl"
    m.export(f)
    return f


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    out = tmp_path_factory.mktemp("k") / "k.json"
    assert main(["calibrate", "stiffness", str(EXAMPLE_PUSH), "--out", str(out)]) == 0
    return out


def true_arm():
    """The simulated arm examples/simulate_push.py pushed: the realistic world of its seed (its
    compliance is of another structure than ronaf's models), exact kinematics."""
    from ronaf.compensation.sim.world import make_cell, world_params
    from ronaf.models.robot import Robot

    sys.path.insert(0, str(EXAMPLE_PUSH.parent))
    from simulate_push import SEED

    robot = Robot()
    return make_cell(world_params({"world": "realistic", "seed": SEED}), np.eye(4), robot=robot).compliance


def test_calibrate_stiffness_writes_the_model(identified):
    """The identified joint model against the arm the pushes were made on, at poses around the
    pushed ones, for 25 N (the pushes' force) in any direction: within 10 % of the true deflection
    (3 % measured; at 5 N the arm's backlash, which no linear model has, makes it up to 24 %)."""
    from ronaf.compensation.calibration.files import compliance_model

    d = json.loads(identified.read_text())
    assert d["model"] == "joint" and d["kq"][5] is None  # the last joint folded into the tool term
    assert np.asarray(d["C"]).shape == (3, 3) and min(d["r2"]) > 0.9
    # the pose-averaged diagonal is of the paper's order (17.5, 19.3, 86.7 N/mm; Table 1)
    np.testing.assert_allclose(d["k"], PAPER_K, rtol=0.25)
    robot, true = Robot(), true_arm()
    model = compliance_model("joint", robot, d)
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(20):
        q = robot.nominal_q + np.deg2rad(rng.uniform(-15, 15, 6))
        X_WT, J = robot.fk_jacobian(q)
        for u in rng.normal(size=(5, 3)):
            F = 25.0 * u / np.linalg.norm(u)
            d_true = true.deflection(X_WT, J, F)
            worst = max(worst, np.linalg.norm(model.compliance_from_fk(X_WT, J) @ F - d_true) / np.linalg.norm(d_true))
    assert worst < 0.1, worst


def test_calibrate_refuses_bad_files(tmp_path, capsys):
    f = tmp_path / "few.csv"
    f.write_text("fx,fy,fz,dx,dy,dz\n1,0,0,1e-4,0,0\n")
    assert main(["calibrate", "stiffness", str(f), "--out", str(tmp_path / "k.json")]) == 2
    assert "at least" in capsys.readouterr().err
    assert not (tmp_path / "k.json").exists()


def test_the_tool_bench_is_fitted_recorded_and_refused_when_malformed(tmp_path, capsys):
    """--tool-bench: the example bench (simulate_push.py's tool, 9 um/N of shank and 4 urad/N of
    holder at 40 mm: 9.16 um/N) fitted to the indicator's resolution and recorded beside the models;
    a file without the columns refused, nothing written."""
    import json

    out = tmp_path / "k.json"
    bench = EXAMPLE_PUSH.with_name("tool_bench.csv")
    assert main(["calibrate", "stiffness", str(EXAMPLE_PUSH), "--tool-bench", str(bench), "--out", str(out)]) == 0
    assert "unseen_tool_um_per_n" in capsys.readouterr().out
    assert abs(json.loads(out.read_text())["tool_bench_m_per_n"] - 9.16e-6) < 2e-6 / 20.0
    bad = tmp_path / "bench.csv"
    bad.write_text("load,mm\n1,0.01\n")
    assert main(["calibrate", "stiffness", str(EXAMPLE_PUSH), "--tool-bench", str(bad), "--out", str(tmp_path / "k2.json")]) == 2
    assert "load_n" in capsys.readouterr().err and not (tmp_path / "k2.json").exists()


def run_on_sim(robot, q, F_W, t, compliance=None):
    cell = SimCell(robot=robot, compliance=compliance or JointStiffness(), force=ForceProfile(t + 0.004, F_W),
                   servo_delay_cycles=0)
    cell.reset(q[0])
    return np.array([cell.step(qk).X_WT_actual[:3, 3] for qk in q])


@pytest.mark.parametrize("variant", ["default", "identified", "placement", "none"])
def test_plan_joints_land_on_the_path(tmp_path, disc_file, identified, variant):
    robot = Robot()
    args = ["plan", str(disc_file), "--out", str(tmp_path / "p"), "--no-picture"]
    X_WI = None
    if variant == "identified":
        args += ["--stiffness", str(identified)]
    if variant == "none":
        args += ["--compensation", "none"]
    if variant == "placement":
        X_WI = make_pose(rot_z(np.deg2rad(25)), robot.X_WT(robot.nominal_q)[:3, 3] + np.array([-0.03, 0.05, 0.02]))
        (tmp_path / "X_WI.json").write_text(json.dumps({"X_WI": X_WI.tolist()}))
        args += ["--placement", str(tmp_path / "X_WI.json")]
    assert main(args) == 0
    plan, joints = load(tmp_path / "p" / "plan.csv"), load(tmp_path / "p" / "joints.csv")
    meta = json.loads((tmp_path / "p" / "plan.json").read_text())
    X_WI = np.asarray(meta["X_WI"]) if X_WI is None else X_WI
    np.testing.assert_allclose(np.asarray(meta["X_WI"]), X_WI, atol=1e-12)
    assert list(joints) == ["t", "q1", "q2", "q3", "q4", "q5", "q6"]
    np.testing.assert_array_equal(joints["t"], plan["t"])
    q = np.column_stack([joints[f"q{i}"].astype(float) for i in range(1, 7)])
    p_I = np.column_stack([plan[k].astype(float) for k in ("x", "y", "z")])
    F_I = np.column_stack([plan[k].astype(float) for k in ("fx", "fy", "fz")])
    t = plan["t"].astype(float)
    # continuous and within limits over the whole plan
    assert np.all(np.abs(np.diff(q, axis=0)) <= robot.v_max * meta["dt"] + 1e-12)
    assert all(robot.within_limits(qk) for qk in q[::100])
    # the 1500 setpoints around the largest force, run on the simulated arm
    k = int(np.argmax(np.linalg.norm(F_I, axis=1)))
    sl = slice(max(0, k - 750), k + 750)
    F_W = F_I[sl] @ X_WI[:3, :3].T
    planned_W = p_I[sl] @ X_WI[:3, :3].T + X_WI[:3, 3]
    if variant == "identified":
        # accuracy: the model identified from the example's pushes, on the arm that made them (a
        # compliance of its own structure, with backlash): at least 90 % of its deflection compensated
        # (0.050 mm left of 0.77 mm measured)
        true = true_arm()
        err = np.linalg.norm(run_on_sim(robot, q[sl], F_W, t[sl] - t[sl][0], true) - planned_W, axis=1)
        undone = np.array([np.linalg.norm(true.deflection(*robot.fk_jacobian(qk), f)) for qk, f in zip(q[sl], F_W)])
        assert undone.max() > 0.5e-3 and err.max() <= 0.1 * undone.max(), (err.max(), undone.max())
        return
    # the other variants are checks of the pipeline (files, placement, joints): the plan's joints
    # carry out its own model exactly, run on an arm of that model
    actual_W = run_on_sim(robot, q[sl], F_W, t[sl] - t[sl][0])
    err = np.linalg.norm(actual_W - planned_W, axis=1)
    if variant == "none":
        deflection = np.array([JointStiffness().compliance_W(robot, qk) @ f for qk, f in zip(q[sl], F_W)])
        np.testing.assert_allclose(err, np.linalg.norm(deflection, axis=1), atol=2e-6)
        assert err.max() > 0.5e-3
        np.testing.assert_allclose(np.column_stack([plan[c].astype(float) for c in ("x_cmd", "y_cmd", "z_cmd")]), p_I, atol=1e-9)
    else:
        assert err.max() <= 0.02e-3, err.max()
        # x_cmd moves against the force: the command is offset opposite to the expected deflection
        d_I = np.column_stack([plan[c].astype(float) for c in ("x_cmd", "y_cmd", "z_cmd")])[sl] - p_I[sl]
        assert np.median(np.einsum("ij,ij->i", d_I, F_I[sl])) < 0


def test_plan_refuses_bad_placement_and_stiffness(tmp_path, disc_file, capsys):
    bad = tmp_path / "X.txt"
    bad.write_text("1 0 0 580\n0 1 0 0\n0 0 1 250\n0 0 0 1\n")  # millimetres
    assert main(["plan", str(disc_file), "--placement", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "metres" in capsys.readouterr().err
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"k": [1e4, 1e4, 1e5], "C": np.eye(3).tolist()}))
    assert main(["plan", str(disc_file), "--stiffness", str(k), "--compensation", "joint", "--out", str(tmp_path / "o")]) == 2
    assert "no joint model" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
