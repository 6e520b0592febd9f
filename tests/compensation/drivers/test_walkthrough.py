"""docs/CELL.md's calibration steps on the example files: each output is the next command's input,
and the assembled calibration is the simulated cell's own (which `ronaf sim` builds)."""

import json
from pathlib import Path

import numpy as np

from ronaf.compensation.cli.main import main
from ronaf.compensation.online.tables import corrector_config
from ronaf.compensation.sim.cell import SimCell
from ronaf.models.poses import invert_pose, make_pose

EX = Path(__file__).resolve().parents[3] / "examples"


def walkthrough(d: Path) -> Path:
    steps = [["calibrate", "pivot", EX / "pointer_pivot.csv", "--body", "pointer", "--out", d / "pointer.json"],
             ["calibrate", "pivot", EX / "tool_pivot.csv", "--body", "tool", "--out", d / "tool.json"],
             ["register", EX / "robot_tracker.csv", "--out", d / "X_WO.json"],
             ["register", EX / "landmarks_DI.csv", "--out", d / "X_DI.json"],
             ["calibrate", "assemble", d / "pointer.json", d / "tool.json", d / "X_WO.json", d / "X_DI.json",
              "--out", d / "calibration.json"]]
    for step in steps:
        assert main([str(a) for a in step]) == 0, step
    return d / "calibration.json"


def test_the_example_files_calibrate_the_simulated_cell(tmp_path):
    cal = json.loads(walkthrough(tmp_path).read_text())
    cell = SimCell()
    # the tool pivot's 0.1 mm of noise over 40 poses, the landmarks' 0.3 mm FLE over five
    assert np.linalg.norm(np.array(cal["X_MT"])[:3, 3] - invert_pose(cell.X_TM)[:3, 3]) < 0.1e-3
    X_DI_true = invert_pose(make_pose(np.eye(3), np.array([0.03, 0.02, 0.0])))  # ronaf sim's reference by the implant
    assert np.linalg.norm(np.array(cal["X_DI"])[:3, 3] - X_DI_true[:3, 3]) < 0.5e-3
    X_WO = np.array(cal["X_WO"])
    p = cell.robot.X_WT(cell.robot.nominal_q)[:3, 3]  # at the milling site
    assert np.linalg.norm((X_WO @ invert_pose(cell.X_WO) @ np.append(p, 1))[:3] - p) < 0.5e-3
    assert abs(np.linalg.norm(cal["pointer_tip_offset"]) - 0.15) < 0.1e-3
    cfg = corrector_config({}, tmp_path / "calibration.json")  # what ronaf serve --calibration reads
    assert cfg.X_MT is not None and cfg.X_DI is not None


def test_the_placement_composed_from_the_files_is_where_the_simulated_implant_lies(tmp_path, capsys):
    """docs/CELL.md step 3 from files: X_WI = X_WO X_OD X_DI (``calibrate place``) lies where the
    simulated cell's implant is, within what the two registrations leave (each under 0.5 mm at the
    site, above), and ``ronaf plan --placement`` takes it; a patient registration given as the
    placement is refused with the command that composes one."""
    walkthrough(tmp_path)
    assert main(["calibrate", "place", str(tmp_path / "X_WO.json"), str(tmp_path / "X_DI.json"), "--reference",
                 str(EX / "reference_pose.csv"), "--out", str(tmp_path / "X_WI.json")]) == 0
    X_WI = np.array(json.loads((tmp_path / "X_WI.json").read_text())["X_WI"])
    cell = SimCell()
    X_WI_true = cell.X_WD0 @ invert_pose(make_pose(np.eye(3), np.array([0.03, 0.02, 0.0])))
    for p_I in ([0.0, 0.0, 0.0], [0.01, 0.0, -0.004], [-0.01, 0.005, -0.004]):  # the bed, 2 cm across
        p = np.append(p_I, 1.0)
        assert np.linalg.norm((X_WI @ p - X_WI_true @ p)[:3]) < 1.0e-3
    capsys.readouterr()
    assert main(["plan", str(EX / "small_bed.stl"), "--units", "mm", "--placement", str(tmp_path / "X_DI.json"),
                 "--out", str(tmp_path / "refused")]) != 0
    assert "compose X_WI with `ronaf calibrate place" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
    assert main(["plan", str(EX / "small_bed.stl"), "--units", "mm", "--placement", str(tmp_path / "X_WI.json"),
                 "--no-picture", "--out", str(tmp_path / "plan")]) == 0
    assert np.allclose(json.loads((tmp_path / "plan" / "plan.json").read_text())["X_WI"], X_WI)
