"""3. Make the example inputs the README's commands use, from the simulated cell:
`python examples/make_inputs.py` writes, next to this file,

- `tool_pivot.csv`: tracker poses of the tool marker while the robot pivots the burr about its
  centre (16 numbers per line, row-major 4x4, translations in mm), for `ronaf calibrate pivot`;
- `landmarks.csv`: five landmarks, planned in the implant frame and touched in the robot frame with
  0.3 mm of localisation error (`x_W,y_W,z_W,x_I,y_I,z_I`, mm), for `ronaf register`;
- `small_bed.stl`: a small bed (a disc, 4 mm radius, 1 mm deep; mm), quick to plan and dry-run.

`dry-run.toml` (a dry-run configuration) is written by hand; see docs/CONFIG.md.
"""

from pathlib import Path

import manifold3d as m3
import numpy as np
import trimesh

from ronaf.compensation.calibration.experiments import simulate_tool_pivot
from ronaf.compensation.precomp.precompensate import nominal_X_WI
from ronaf.models.cell import SimCell
from ronaf.models.io import atomic_write_bytes, atomic_write_text
from ronaf.models.poses import make_pose, rot_z
from ronaf.models.robot import Robot

HERE = Path(__file__).resolve().parent


def tool_pivot() -> str:
    poses, *_ = simulate_tool_pivot(SimCell(seed=11), n_poses=40, cone_deg=25.0, seed=11)
    lines = ["# X_OM, the tool marker in the tracker frame, row-major 4x4, translation in mm"]
    for X in poses:
        Y = X.copy()
        Y[:3, 3] *= 1e3
        lines.append(",".join(f"{v:.6f}" for v in Y.ravel()))
    return "\n".join(lines) + "\n"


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


def main() -> None:
    atomic_write_text(HERE / "tool_pivot.csv", tool_pivot())
    atomic_write_text(HERE / "landmarks.csv", landmarks())
    atomic_write_bytes(HERE / "small_bed.stl", small_bed())
    print(f"wrote {HERE / 'tool_pivot.csv'}, {HERE / 'landmarks.csv'}, {HERE / 'small_bed.stl'}")


if __name__ == "__main__":
    main()
