"""A plan on its way to the streamer: plan.json and plan.npz in one uncompressed zip (nothing to
compress at each start), the CSV files only where the arrays are not the plan's any more."""

import io
import shutil
import zipfile

import numpy as np
import pytest

from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.plans import pack_plan, unpack_plan
from ronaf.models.errors import RonafValueError


def _names(data: bytes) -> dict[str, int]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {i.filename: i.compress_type for i in z.infolist()}


def test_a_plan_travels_as_its_arrays_uncompressed_and_arrives_the_same(disc_plan_dir, tmp_path):
    data = pack_plan(disc_plan_dir)
    assert _names(data) == {"plan.json": zipfile.ZIP_STORED, "plan.npz": zipfile.ZIP_STORED}
    got = StreamPlan.from_dir(unpack_plan(data, tmp_path / "got"))
    ref = StreamPlan.from_dir(disc_plan_dir)
    for k in ("t", "p_I", "p_cmd_I", "F_I", "q", "X_WI"):
        np.testing.assert_array_equal(getattr(got, k), getattr(ref, k))
    assert sorted(p.name for p in (tmp_path / "got").iterdir()) == ["plan.json", "plan.npz"]
    # the plan reply carries the whole directory, for the one who asked for the plan
    assert {"plan.csv", "joints.csv", "plan.json", "plan.npz"} <= set(_names(pack_plan(disc_plan_dir, whole=True)))


def test_an_edited_plan_travels_as_its_csv_files(disc_plan_dir, tmp_path):
    """A plan.csv edited by hand is the plan the user means: its arrays are not sent, the CSV files are."""
    d = tmp_path / "edited"
    shutil.copytree(disc_plan_dir, d)
    lines = (d / "plan.csv").read_text().splitlines()
    (d / "plan.csv").write_text("\n".join(lines[:-1]) + "\n")  # the last setpoint dropped
    (d / "joints.csv").write_text("\n".join((d / "joints.csv").read_text().splitlines()[:-1]) + "\n")
    data = pack_plan(d)
    assert set(_names(data)) == {"plan.csv", "joints.csv", "plan.json"}
    got = StreamPlan.from_dir(unpack_plan(data, tmp_path / "got"))
    assert got.n == StreamPlan.from_dir(disc_plan_dir).n - 1


def test_a_packed_plan_without_its_files_is_refused_by_name(disc_plan_dir, tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.write(disc_plan_dir / "plan.json", "plan.json")
        z.writestr("evil.sh", "rm -rf /")
    with pytest.raises(RonafValueError, match="plan payload lacks"):
        unpack_plan(buf.getvalue(), tmp_path / "x")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n in ("plan.json", "plan.npz"):
            z.write(disc_plan_dir / n, n)
        z.writestr("evil.sh", "rm -rf /")
    unpack_plan(buf.getvalue(), tmp_path / "y")
    assert sorted(p.name for p in (tmp_path / "y").iterdir()) == ["plan.json", "plan.npz"]  # nothing else written
    with pytest.raises(RonafValueError, match="not a plan directory"):
        pack_plan(tmp_path / "nothing-here")
