"""Write the Soundbridge-like dummy implant (26 x 16 mm, 4 mm deep, one rounded end) as an STL
in millimetres: `python examples/make_dummy.py [OUT.stl]`. Then: `ronaf plan examples/soundbridge_dummy.stl`."""

import sys
from pathlib import Path

from ronaf.models.io import atomic_write_bytes
from ronaf.planner.cavity import soundbridge_dummy


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("soundbridge_dummy.stl")
    mesh = soundbridge_dummy()
    mesh.apply_scale(1e3)  # files at the edge are in mm
    atomic_write_bytes(out, mesh.export(file_type="stl"))
    print(f"wrote {out} ({len(mesh.faces)} triangles, extents {mesh.extents.round(2)} mm)")


if __name__ == "__main__":
    main()
