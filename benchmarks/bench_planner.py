"""Path planning and timing of the Soundbridge dummy and the test shapes; prints seconds.

Also times the dummy with a naive constant feed next to the force-limited timing in the same run:
milling time and force peaks."""

import time

import numpy as np

from ronaf.models.milling import BONE, CuttingForceModel
from ronaf.planner.cavity import soundbridge_dummy
from ronaf.planner.feeds import FeedParams, engagement
from ronaf.planner.plan import PathParams, plan_path
from ronaf.planner.trajectory import time_path


def best_of(fn, n=3):
    best = np.inf
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    mesh = soundbridge_dummy()
    print("path planning, Soundbridge dummy (26 x 16 x 4 mm)")
    for so in (None, 0.5e-3, 1.2e-3):
        pp = PathParams(stepover=so)
        t, (path, rep) = best_of(lambda: plan_path(mesh, pp))
        print(f"  stepover {pp.effective_stepover * 1e3:.3f} mm: {t:.3f} s, {len(path)} vertices, {path.length() * 1e3:.0f} mm")
    for L in (13e-3, 26e-3, 52e-3):
        m = soundbridge_dummy(length=L, width=L * 16 / 26)
        t, (path, rep) = best_of(lambda: plan_path(m, PathParams()))
        print(f"  size {L * 1e3:.0f} x {L * 16 / 26 * 1e3:.0f} mm: {t:.3f} s, {len(path)} vertices")
    path, _ = plan_path(mesh, PathParams())
    r = 2.25e-3
    t0 = time.perf_counter()
    tr = time_path(path, r, FeedParams(), )
    t_time = time.perf_counter() - t0
    f = np.linalg.norm(tr.force, axis=1)
    print("\ntiming, dummy, force limit 30 N")
    print(f"  force-limited: {len(tr.t)} setpoints, milling {tr.duration:.1f} s, max |F| {f.max():.1f} N, compute {t_time:.2f} s")
    # naive constant feed: 2 mm/s cutting, 0.5 mm/s plunging, at the same engagement
    pts, kind, _ = path.densify(0.1e-3)
    A = engagement(pts, r)
    seg = np.diff(pts, axis=0)
    L = np.linalg.norm(seg, axis=1)
    u = np.vstack([[0, 0, -1.0], seg / np.maximum(L, 1e-15)[:, None]])
    for feed in (2e-3, 3e-3):
        v = np.where(kind == 0, 0.5e-3, np.where(kind == 3, 20e-3, feed))
        Fc = np.linalg.norm(CuttingForceModel(BONE, r).force_I(A, v, u), axis=1)
        T = float((np.concatenate([[0], L]) / v).sum())
        print(f"  constant {feed * 1e3:.0f} mm/s: milling {T:.1f} s, max |F| {Fc.max():.1f} N, "
              f"{(Fc > 30).mean() * 100:.1f} % of samples over 30 N")


if __name__ == "__main__":
    main()
