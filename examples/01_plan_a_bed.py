"""Plan a bed and look at it: the layered concentric path of the test bed (examples/small_bed.stl, a
disc 8 mm across and 1 mm deep), timed under the force-based feed limits.

    python examples/01_plan_a_bed.py [OUT_DIR]      # default ./example-plan

Prints the path's layers, the setpoints, the milling time and the largest predicted force, and
draws the path from above and the feed and force along it into OUT_DIR/plan.png."""

import io
import sys
from pathlib import Path

import matplotlib
import numpy as np

from ronaf.models.io import atomic_write_bytes
from ronaf.planner import PlanParams, make_plan
from ronaf.planner.cavity import load_shape

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the backend is chosen

HERE = Path(__file__).parent


def main(out: Path) -> None:
    mesh = load_shape(HERE / "small_bed.stl", "mm")  # the implant shape in m, frame I (z = 0 at the bone surface)
    plan = make_plan(mesh, PlanParams())  # the defaults of `ronaf plan`: 4.5 mm burr, 1 mm layers, 30 N
    tr = plan.trajectory
    force = np.linalg.norm(tr.force, axis=1)
    r = plan.params.path.tool_radius
    z = tr.position[:, 2].min()
    print(f"path      {plan.report.layers} layer(s), {len(plan.path.points)} vertices, {tr.s[-1] * 1e3:.0f} mm long; "
          f"lowest burr centre z = {z * 1e3:.2f} mm, so the floor at {(z - r) * 1e3:.2f} mm (bed and clearance)")
    print(f"timing    {len(tr.t)} setpoints at {plan.params.timing.dt * 1e3:.0f} ms: {tr.t[-1]:.1f} s of milling, "
          f"feed up to {tr.v.max() * 1e3:.1f} mm/s, predicted |F| up to {force.max():.1f} N "
          f"(limit {plan.params.feeds.force_limit:.0f} N)")

    fig, (top, along) = plt.subplots(1, 2, figsize=(10, 4))
    p = tr.position * 1e3
    top.plot(p[:, 0], p[:, 1], lw=0.6)
    top.set(aspect="equal", xlabel="x (mm, I)", ylabel="y (mm, I)", title="burr centre from above")
    along.plot(tr.t, tr.v * 1e3, lw=0.8, label="feed (mm/s)")
    along.plot(tr.t, force, lw=0.8, label="predicted |F| (N)")
    along.set(xlabel="t (s)", title="along the path")
    along.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "plan.png", buf.getvalue())
    print(f"wrote     {out / 'plan.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("example-plan"))
