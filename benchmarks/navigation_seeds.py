"""The local map and the breakthrough detector over seeds of the realistic world (docs/NAVIGATION.md).

    python benchmarks/navigation_seeds.py [--seeds 5] [--dummy] [--out DIR]

Runs ``ronaf dry-run --variants full`` with the breakthrough detector on, on the test bed
(examples/small_bed.stl: 8 mm across, 1 mm deep) without a thin spot, and with a thin spot under its
centre whose inner surface lies 0.4 mm above the planned floor, with the detector on and off; with
``--dummy`` also the whole dummy bed
(4 mm deep, through the diploe) without a thin spot. Prints the median and the worst over the
seeds of the map's error, the breakthrough figures and the false alarms.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPOT = "thin_spots = [[0.0, 0.0, 2.0, 0.6]]\n"  # the small bed's floor is at -1 mm: the spot's inner surface 0.4 mm above it
ON, OFF = "\n[breakthrough]\nenabled = true\n", "\n[breakthrough]\nenabled = false\n"
CASES = {"test bed": ("examples/small_bed.stl", ON), "test bed, thin spot": ("examples/small_bed.stl", SPOT + ON),
         "test bed, thin spot, detector off": ("examples/small_bed.stl", SPOT + OFF), "dummy": ("dummy", ON)}
KEYS = ("map_rms_error_mm", "map_max_error_mm", "breakthrough_mm", "breached_area_mm2", "detection_latency_ms",
        "detections", "false_alarms")


def run_case(shape: str, extra: str, seeds: int, out: Path) -> list[dict]:
    """The full variant's metrics of each seed of one case."""
    cfg = out / "dry-run.toml"
    cfg.write_text('[sim]\nworld = "realistic"\n' + extra)
    shape_arg = [] if shape == "dummy" else [str(ROOT / shape)]
    with open(out / "dry-run.log", "w") as log:  # the dry run's progress and report lines
        subprocess.run([sys.executable, "-m", "ronaf.compensation.cli", "dry-run", *shape_arg, "--variants", "full",
                        "--config", str(cfg), "--seeds", str(seeds), "--seed", "0", "--out", str(out / "dr")], check=True,
                       stdout=log, stderr=subprocess.STDOUT)
    return [json.loads((out / "dr" / f"seed-{s}" / "metrics.json").read_text())["variants"]["full"] for s in range(seeds)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--dummy", action="store_true", help="also the whole dummy bed (about 1.5 min per seed)")
    ap.add_argument("--out", type=Path, default=None, help="keep the dry runs here (default: a temporary directory)")
    args = ap.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="ronaf-nav-"))
    print(f"full variant, realistic world, seeds 0-{args.seeds - 1}: median (worst)")
    print(f"{'case':36s} " + " ".join(f"{k:>22s}" for k in KEYS))
    for name, (shape, extra) in CASES.items():
        if shape == "dummy" and not args.dummy:
            continue
        out = base / name.replace(" ", "_").replace(",", "")
        out.mkdir(parents=True, exist_ok=True)
        per = run_case(shape, extra, args.seeds, out)
        cells = []
        for k in KEYS:
            v = [p[k] for p in per if p.get(k) is not None]
            if not v:
                cells.append(f"{'-':>22s}")
                continue
            cells.append(f"{np.median(v):>12.3f} ({max(v):>7.3f})")
        print(f"{name:36s} " + " ".join(cells), flush=True)


if __name__ == "__main__":
    main()
