"""Run a study: the dry run of a small bed (a disc 5 mm across, 0.6 mm deep) on the realistic world
over four seeds, ``none`` and ``full`` each, on a dask LocalCluster of this machine (``ronaf study``;
docs/STUDY.md), then its table read back.

    python examples/05_run_a_study.py [OUT_DIR]   # default ./example-study

OUT_DIR gets the study file, runs.csv (a row per run and variant), summary.json (median, p95 and
worst of every figure, and the rate of runs over each overcut threshold with its 95 % upper bound)
and the distributions' plots. Run it again with the same OUT_DIR and it skips the runs it has."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import trimesh

from ronaf.models.io import atomic_write_bytes, atomic_write_text

STUDY = """[study]
shape = "disc.stl"
units = "mm"
variants = ["none", "full"]
seeds = 4
first_seed = 100
overcut_thresholds_mm = [0.05, 0.1]
"""


def main(out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    disc = trimesh.creation.cylinder(radius=2.5, height=0.6)  # mm
    disc.apply_translation([0.0, 0.0, -0.3])  # its top at the bone surface
    atomic_write_bytes(out / "disc.stl", disc.export(file_type="stl"))
    atomic_write_text(out / "study.toml", STUDY)
    done = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli", "study", str(out / "study.toml"),
                           "--out", str(out)])
    if done.returncode != 0:
        return done.returncode
    with open(out / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    failed = [r for r in rows if r["error"]]
    print(f"runs.csv: {len(rows)} rows, {len(failed)} failed")
    for variant in ("none", "full"):
        mine = [r for r in rows if r["variant"] == variant and not r["error"]]
        for name in ("anatomical_max_error_mm", "anatomical_max_overcut_mm"):
            v = sorted(float(r[name]) for r in mine)
            print(f"  {variant:5s} {name:26s} median {v[len(v) // 2]:.3f} mm, worst {v[-1]:.3f} mm over {len(v)} seeds")
    summary = json.loads((out / "summary.json").read_text())
    seeds = summary["seeds"]
    print(f"summary.json: the figures of {', '.join(summary['variants'])} over seeds {seeds[0]}-{seeds[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("example-study")))
