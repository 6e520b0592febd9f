"""Pivot calibration against scikit-surgerycalibration on the same simulated recordings.

Run in an environment that also has the peer (it is not a ronaf dependency):
    python -m venv .peer && .peer/bin/pip install scikit-surgerycalibration
    PYTHONPATH=. .peer/bin/python benchmarks/bench_pivot.py
Without the peer installed, ronaf's methods alone are measured.
Prints tip-offset error (mean, p95, mm) and time per calibration (ms)."""

import time

import numpy as np

from ronaf.compensation.calibration.pivot import pivot_calibration
from ronaf.compensation.sim.experiments import pivot_motion
from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig

try:
    from sksurgerycalibration.algorithms.pivot import pivot_calibration as peer_pivot
except ImportError:  # the peer is optional
    peer_pivot = None


def recordings(rad, noise, reps, n=100, cone=30.0, glitch=0.0, seed=0):
    rng = np.random.default_rng(seed)
    tip = np.array([0.0, 0.0, -rad])
    out = []
    for _ in range(reps):
        X = pivot_motion(tip, np.array([0.05, 0.1, -1.1]), n, cone, rng)
        tr = SimTracker(TrackerConfig(noise_rms=noise, rot_noise_rms=0.5e-3 * noise / 0.05e-3), rng)
        Xm = np.array([tr.measure(x) for x in X])
        if glitch:
            k = rng.choice(n, int(glitch * n), replace=False)
            Xm[k, :3, 3] += rng.normal(0, 3e-3, (len(k), 3))
        out.append(Xm)
    return tip, out


def methods():
    ms = {
        "ronaf algebraic+robust": lambda X: pivot_calibration(X, "algebraic").tip_offset,
        "ronaf algebraic": lambda X: pivot_calibration(X, "algebraic", robust=False).tip_offset,
        "ronaf mls (paper)": lambda X: pivot_calibration(X, "mls", robust=False).tip_offset,
        "ronaf mls-refined": lambda X: pivot_calibration(X, "mls-refined", robust=False).tip_offset,
    }
    if peer_pivot is not None:
        # the peer works in whatever units it is given; feed it millimetres, as its users do
        def peer(method):
            def run(X):
                Xmm = X.copy()
                Xmm[:, :3, 3] *= 1e3
                return np.ravel(peer_pivot(Xmm, {"method": method})[0]) * 1e-3
            return run
        ms["sksurgery aos"] = peer("aos")
        ms["sksurgery sphere_fitting"] = peer("sphere_fitting")
    return ms


def main() -> None:
    print("tip-offset error, mean / p95 [mm]; time per calibration [ms]; 100 poses, 30 deg cone, 50 recordings each")
    ms = methods()
    scenarios = [(r, nz, 0.0) for nz in (0.05e-3, 0.15e-3, 0.35e-3) for r in (0.088, 0.21)] + [(0.12, 0.05e-3, 0.05)]
    for rad, noise, glitch in scenarios:
        tip, recs = recordings(rad, noise, 50, glitch=glitch)
        head = f"radius {rad * 1e3:.0f} mm, noise {noise * 1e3:.2f} mm" + (f", {glitch * 100:.0f} % glitches" if glitch else "")
        print(head)
        for name, fn in ms.items():
            errs, ts = [], []
            for X in recs:
                t0 = time.perf_counter()
                est = fn(X)
                ts.append(time.perf_counter() - t0)
                errs.append(np.linalg.norm(est - tip))
            errs = np.array(errs) * 1e3
            print(f"  {name:26s} {errs.mean():7.3f} / {np.percentile(errs, 95):7.3f} mm   {np.median(ts) * 1e3:6.2f} ms")


if __name__ == "__main__":
    main()
