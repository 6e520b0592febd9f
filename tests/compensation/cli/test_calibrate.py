"""`ronaf calibrate pivot` and `ronaf register` end to end on simulated recordings."""

import json

import numpy as np
import pytest

from ronaf.compensation.calibration.files import read_placement
from ronaf.compensation.cli.main import main
from ronaf.compensation.sim.experiments import pivot_motion
from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig
from ronaf.models.robot import make_pose, rot_x, rot_z


def recording(rng, tip, n=120, cone=30.0):
    X = pivot_motion(tip, np.array([0.05, 0.1, -1.1]), n, cone, rng)
    tr = SimTracker(TrackerConfig(noise_rms=0.05e-3), rng)
    X = np.array([tr.measure(x) for x in X])
    X[:, :3, 3] *= 1e3  # files in mm
    return X


@pytest.mark.parametrize("layout", ["rows16", "blocks", "csv"])
def test_calibrate_pivot_formats(tmp_path, layout, capsys):
    rng = np.random.default_rng(5)
    tip = np.array([0.002, -0.001, -0.13])
    X = recording(rng, tip)
    f = tmp_path / "poses.txt"
    if layout == "rows16":
        np.savetxt(f, X.reshape(-1, 16))
    elif layout == "blocks":
        f.write_text("\n\n".join("\n".join(" ".join(f"{v:.9g}" for v in row) for row in x) for x in X))
    else:
        np.savetxt(f, X.reshape(-1, 16), delimiter=",",
                   header=",".join(f"m{i}{j}" for i in range(4) for j in range(4)), comments="")
    out = tmp_path / "pivot.json"
    assert main(["calibrate", "pivot", str(f), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert np.linalg.norm(np.array(d["tip_offset"]) - tip) < 0.3e-3
    for k in ("pivot_point", "rms_error", "method", "n_poses", "angular_spread_deg"):
        assert k in d
    assert d["n_poses"] + d["n_outliers"] == 120
    assert 0.02e-3 < d["rms_error"] < 0.2e-3
    assert "RMS" in capsys.readouterr().out


def test_calibrate_pivot_refuses_static_and_transposed(tmp_path, capsys):
    X = np.repeat(np.eye(4)[None], 30, axis=0)
    X[:, :3, 3] = [10.0, 20.0, -1000.0]
    f = tmp_path / "static.txt"
    np.savetxt(f, X.reshape(-1, 16))
    assert main(["calibrate", "pivot", str(f), "--out", str(tmp_path / "o.json")]) == 2
    assert "static" in capsys.readouterr().err
    Xt = np.transpose(recording(np.random.default_rng(1), np.array([0, 0, -0.1])), (0, 2, 1))
    np.savetxt(f, Xt.reshape(-1, 16))
    assert main(["calibrate", "pivot", str(f), "--out", str(tmp_path / "o.json")]) == 2
    assert "transposed" in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def landmarks_csv(path, X_WI, P_I, noise, rng):
    P_W = P_I @ X_WI[:3, :3].T + X_WI[:3, 3] + rng.normal(0, noise / np.sqrt(3), P_I.shape)
    lines = ["x_W,y_W,z_W,x_I,y_I,z_I"] + [",".join(f"{v * 1e3:.6f}" for v in np.concatenate([w, i])) for w, i in zip(P_W, P_I)]
    path.write_text("\n".join(lines) + "\n")


def test_register_writes_a_placement_plan_reads(tmp_path):
    rng = np.random.default_rng(2)
    X_WI = make_pose(rot_z(0.5) @ rot_x(0.1), np.array([0.58, 0.03, 0.24]))
    P_I = np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [-0.02, -0.015, -0.003], [0.015, 0.02, -0.002]])
    f = tmp_path / "pairs.csv"
    landmarks_csv(f, X_WI, P_I, 0.35e-3, rng)
    out = tmp_path / "X_WI.json"
    assert main(["register", str(f), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["go"] and d["frames"] == {"A": "W", "B": "I"}
    X = read_placement(out)
    assert np.linalg.norm(X[:3, 3] - X_WI[:3, 3]) < 1e-3  # ~FLE / sqrt(N) and the expected TRE
    assert np.linalg.norm(X[:3, 3] - X_WI[:3, 3]) < 4 * d["tre"]


def test_register_no_go_is_not_written(tmp_path, capsys):
    rng = np.random.default_rng(3)
    X_WI = make_pose(np.eye(3), np.array([0.58, 0.0, 0.25]))
    P_I = np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [0.02, 0.02, -0.003]])
    f = tmp_path / "pairs.csv"
    landmarks_csv(f, X_WI, P_I, 3e-3, rng)  # 3 mm localisation error
    assert main(["register", str(f), "--out", str(tmp_path / "X.json")]) == 3
    assert "NO-GO" in capsys.readouterr().out
    assert not (tmp_path / "X.json").exists()
