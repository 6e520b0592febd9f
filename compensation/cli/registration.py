"""What every ``ronaf register`` registration ends with: the registration of the point pairs, its
FRE, expected TRE and verdict printed, and the result written on a GO (``report_and_write``); used by
the file-based registration (``register``) and the live ones (``register_live``)."""

from __future__ import annotations

import json

import numpy as np

from ronaf.compensation.calibration.registration import assess, paired_point
from ronaf.models.io import atomic_write_text
from ronaf.models.poses import rotation_angle
from ronaf.models.units import MM


def pose_line(name: str, X: np.ndarray) -> str:
    """A pose as the registration commands print it: its translation (mm) and rotation angle (deg)."""
    t = " ".join(f"{v * 1e3:.3f}" for v in X[:3, 3])
    return f"{name:<16}translation {t} mm, rotation {np.degrees(rotation_angle(X[:3, :3])):.3f} deg"


def report_and_write(args, A: str, B: str, P_A: np.ndarray, P_B: np.ndarray, extra: dict | None = None,
                     confirm=None, target_B: np.ndarray | None = None, target: str | None = None) -> int:
    """Register P_B onto P_A (X_AB), print the FRE, the expected TRE and the verdict, and write the
    result on a GO (or with --force); ``confirm()`` (live) asks before writing."""
    reg = paired_point(P_A, P_B)
    target_B = np.zeros(3) if target_B is None else target_B
    verdict = assess(reg, P_B, target_B, args.fle * MM, args.max_fre * MM, args.max_tre * MM)
    X_AB = reg.X_AB
    print(f"points          {reg.n} pairs, frames {A} <- {B}")
    print(pose_line(f"X_{A}{B}", X_AB))
    print(f"FRE             {reg.fre * 1e3:.3f} mm RMS (largest residual {reg.residuals.max() * 1e3:.3f} mm)")
    print(f"expected TRE    {verdict.tre * 1e3:.3f} mm RMS at {target or f'the {B} origin'} (FLE {args.fle:g} mm)")
    print(f"verdict         {'GO' if verdict.go else 'NO-GO'}: {verdict.reason}")
    if not verdict.go and not args.force:
        print("not written (a no-go); --force writes it anyway")
        return 3
    if confirm is not None and not confirm():
        print("not written")
        return 4
    out = {f"X_{A}{B}": X_AB.tolist(), "frames": {"A": A, "B": B}, "units": "m", "fre": reg.fre, "tre": verdict.tre,
           "tre_target_B": target_B.tolist(),
           "fle": args.fle * MM, "go": verdict.go, "reason": verdict.reason, "n": reg.n, "residuals": reg.residuals.tolist()}
    for k, v in (extra or {}).items():
        out[k] = v(X_AB) if callable(v) else v
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(f"wrote           {args.out}")
    return 0
