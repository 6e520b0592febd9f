"""Make the example inputs the README's commands use, from the simulated cell:
`python examples/make_inputs.py` writes, next to this file,

- `tool_pivot.csv`: tracker poses of the tool marker while the robot pivots the burr about its
  centre (16 numbers per line, row-major 4x4, translations in mm), for `ronaf calibrate pivot`;
- `landmarks.csv`: five landmarks, planned in the implant frame and touched in the robot frame with
  0.3 mm of localisation error (`x_W,y_W,z_W,x_I,y_I,z_I`, mm), for `ronaf register`;
- `small_bed.stl`: a small bed (a disc, 4 mm radius, 1 mm deep; mm), quick to plan and dry-run;

and the inputs of the real cell's walkthrough (docs/CELL.md), as the cell `ronaf sim --plan` builds
would give them (its tool marker, tracker and patient reference), so the calibration they make
switches the tracker correction on against `ronaf sim`:

- `pointer_pivot.csv`: tracker poses of the pointer pivoted in a divot (mm), for
  `ronaf calibrate pivot --body pointer`;
- `robot_tracker.csv`: the burr centre at eight robot poses, by the kinematics and through the tool
  marker (`x_W,y_W,z_W,x_O,y_O,z_O`, mm), for `ronaf register` (X_WO);
- `landmarks_DI.csv`: five landmarks touched with the pointer in the patient reference's frame and
  planned in the implant frame (`x_D,...,x_I,...`, mm), for `ronaf register` (X_DI);
- `planned_I.csv`: the same landmarks as planned (`x_I,y_I,z_I`, mm), for `ronaf register --live patient`;
- `reference_pose.csv`: the patient reference's pose in the tracker frame, ten frames held still
  (mm), for `ronaf calibrate place` (X_WI from X_WO, this pose and X_DI).

`dry-run.toml` (a dry-run configuration) is written by hand; see docs/CONFIG.md.
"""

from pathlib import Path

import manifold3d as m3
import numpy as np
import trimesh

from ronaf.compensation.precomp.precompensate import nominal_X_WI
from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.experiments import simulate_tool_pivot
from ronaf.models.io import atomic_write_bytes, atomic_write_text
from ronaf.models.poses import invert_pose, make_pose, rot_x, rot_y, rot_z
from ronaf.models.robot import Robot

HERE = Path(__file__).resolve().parent


def tool_pivot() -> str:
    poses, *_ = simulate_tool_pivot(SimCell(seed=11), n_poses=40, cone_deg=25.0, seed=11)
    return "# X_OM, the tool marker in the tracker frame, row-major 4x4, translation in mm\n" + _pose_rows(poses)


def landmarks() -> str:
    rng = np.random.default_rng(5)
    p_I = np.array([[0.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 12.0, 0.0], [-14.0, -3.0, 0.0], [5.0, -11.0, 1.0]])  # mm
    X0 = nominal_X_WI(Robot())  # the nominal milling pose, turned 8 degrees and moved a few mm
    X_WI = make_pose(X0[:3, :3] @ rot_z(np.radians(8.0)), X0[:3, 3] * 1e3 + np.array([4.0, -3.0, -2.0]))  # mm
    p_W = p_I @ X_WI[:3, :3].T + X_WI[:3, 3] + rng.normal(0.0, 0.3 / np.sqrt(3), p_I.shape)
    rows = ["x_W,y_W,z_W,x_I,y_I,z_I"] + [",".join(f"{v:.4f}" for v in np.concatenate([w, i])) for w, i in zip(p_W, p_I)]
    return "\n".join(rows) + "\n"


def small_bed() -> bytes:
    disc = m3.Manifold.cylinder(1.0, 4.0, 4.0, 256).translate((0.0, 0.0, -1.0))  # mm, below the surface z = 0
    mesh = disc.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts)).export(file_type="stl")


LANDMARKS_I = np.array([[0.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 12.0, 0.0], [-14.0, -3.0, 0.0], [5.0, -11.0, 1.0]])  # mm


def _pose_rows(poses) -> str:
    lines = []
    for X in poses:
        Y = X.copy()
        Y[:3, 3] *= 1e3
        lines.append(",".join(f"{v:.6f}" for v in Y.ravel()))
    return "\n".join(lines) + "\n"


def pointer_pivot() -> str:
    """A pointer (tip 150 mm along its marker's z) pivoted in a divot, 0.1 mm of tracker noise."""
    rng = np.random.default_rng(8)
    tip, c = np.array([0.0, 0.0, 0.15]), np.array([0.05, 0.02, -1.0])
    poses = []
    for _ in range(40):
        R = rot_z(rng.uniform(-0.6, 0.6)) @ rot_x(rng.uniform(-0.4, 0.4)) @ rot_y(rng.uniform(-0.4, 0.4))
        poses.append(make_pose(R, c - R @ tip + rng.normal(0.0, 0.1e-3, 3)))
    return "# X_OP, the pointer's marker in the tracker frame, row-major 4x4, translation in mm\n" + _pose_rows(poses)


def robot_tracker() -> str:
    """The burr centre at eight poses around the milling pose, in W by the kinematics and in O as
    the simulated cell's tracker sees it (0.1 mm of noise)."""
    rng = np.random.default_rng(9)
    cell, robot = SimCell(seed=11), Robot()
    X_OW = invert_pose(cell.X_WO)
    offsets = np.radians([[0, 0, 0, 0, 0, 0], [8, 0, 0, 0, 0, 0], [-8, 5, 0, 0, 0, 0], [0, -5, 6, 0, 0, 0],
                          [5, 4, -6, 0, 10, 0], [-5, -4, 5, 12, -10, 0], [10, -3, 3, 0, 0, 15], [-10, 3, -3, -12, 8, -15]])
    rows = ["x_W,y_W,z_W,x_O,y_O,z_O"]
    for d in offsets:
        p_W = robot.X_WT(robot.nominal_q + d)[:3, 3]
        p_O = X_OW[:3, :3] @ p_W + X_OW[:3, 3] + rng.normal(0.0, 0.1e-3, 3)
        rows.append(",".join(f"{v * 1e3:.4f}" for v in np.concatenate([p_W, p_O])))
    return "\n".join(rows) + "\n"


def landmarks_DI() -> str:
    """The landmarks in the patient reference's frame D of ``ronaf sim``'s cell (the reference 3 cm
    and 2 cm from the implant's origin), touched with 0.3 mm of localisation error."""
    rng = np.random.default_rng(10)
    X_DI = make_pose(np.eye(3), np.array([-30.0, -20.0, 0.0]))  # mm
    p_D = LANDMARKS_I @ X_DI[:3, :3].T + X_DI[:3, 3] + rng.normal(0.0, 0.3 / np.sqrt(3), LANDMARKS_I.shape)
    rows = ["x_D,y_D,z_D,x_I,y_I,z_I"] + [",".join(f"{v:.4f}" for v in np.concatenate([d, i])) for d, i in zip(p_D, LANDMARKS_I)]
    return "\n".join(rows) + "\n"


def reference_pose() -> str:
    """The patient reference as ``ronaf sim``'s tracker sees it while the patient lies as planned:
    ten frames of it held still (X_OD, 0.05 mm and 0.01 degrees of noise)."""
    rng = np.random.default_rng(12)
    cell = SimCell()
    X_OD = invert_pose(cell.X_WO) @ cell.X_WD0
    poses = []
    for _ in range(10):
        w = rng.normal(0.0, np.radians(0.01), 3)
        R = rot_z(w[2]) @ rot_y(w[1]) @ rot_x(w[0]) @ X_OD[:3, :3]
        poses.append(make_pose(R, X_OD[:3, 3] + rng.normal(0.0, 0.05e-3, 3)))
    return "# X_OD, the patient reference in the tracker frame, row-major 4x4, translation in mm\n" + _pose_rows(poses)


def planned_I() -> str:
    return "x_I,y_I,z_I\n" + "".join(",".join(f"{v:.4f}" for v in p) + "\n" for p in LANDMARKS_I)


def main() -> None:
    files = {"tool_pivot.csv": tool_pivot(), "landmarks.csv": landmarks(), "pointer_pivot.csv": pointer_pivot(),
             "robot_tracker.csv": robot_tracker(), "landmarks_DI.csv": landmarks_DI(), "planned_I.csv": planned_I(),
             "reference_pose.csv": reference_pose()}
    for name, text in files.items():
        atomic_write_text(HERE / name, text)
    atomic_write_bytes(HERE / "small_bed.stl", small_bed())
    print(f"wrote {', '.join(str(HERE / n) for n in [*files, 'small_bed.stl'])}")


if __name__ == "__main__":
    main()
