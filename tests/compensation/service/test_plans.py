"""A plan on its way to the streamer: plan.json and plan.npz in one uncompressed zip (nothing to
compress at each start), the CSV files only where the arrays are not the plan's any more."""

import io
import shutil
import zipfile

import numpy as np
import pytest

from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.plans import pack_plan, packed_arrays, unpack_plan
from ronaf.models.errors import FileFormatError, RonafValueError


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


def test_the_streamer_reads_a_packed_plan_in_memory_as_it_would_read_the_directory(disc_plan_dir, tmp_path):
    """A run request with the arrays is read without writing a file: the same plan as the directory's;
    arrays that are not the ones plan.json names, or a damaged plan.npz, are refused by name; a
    request of CSV files is left to unpack_plan."""
    data = pack_plan(disc_plan_dir)
    meta, npz = packed_arrays(data)
    got, ref = StreamPlan.from_packed(meta, npz, tmp_path / "run-1"), StreamPlan.from_dir(disc_plan_dir)
    for k in ("t", "p_I", "p_cmd_I", "F_I", "q", "X_WI"):
        np.testing.assert_array_equal(getattr(got, k), getattr(ref, k))
    assert got.dt == ref.dt and got.tool_radius == ref.tool_radius and not (tmp_path / "run-1").exists()
    with pytest.raises(FileFormatError, match=r"run-1/plan.npz is not the one .*plan.json names"):
        StreamPlan.from_packed(meta, npz[:-10], tmp_path / "run-1")
    lie = meta.replace(b'"sha256": "', b'"sha256": "0')
    with pytest.raises(FileFormatError, match="SHA-256 differs"):
        StreamPlan.from_packed(lie, npz, tmp_path / "run-1")
    d = tmp_path / "edited"
    shutil.copytree(disc_plan_dir, d)
    (d / "plan.csv").write_text((d / "plan.csv").read_text() + "\n")
    assert packed_arrays(pack_plan(d)) is None
    with pytest.raises(RonafValueError, match="not a zip"):
        packed_arrays(b"PK not really")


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


def _edited(disc_plan_dir, tmp_path, name):
    d = tmp_path / name
    shutil.copytree(disc_plan_dir, d)
    return d


def test_a_bad_plan_is_refused_by_ronaf_stream_naming_the_users_file_and_row(disc_plan_dir, tmp_path, capsys):
    """Before anything is sent: a plan.csv cut mid-row is called truncated, a NaN and a joint beyond
    its limit are named with their line or setpoint, in the user's own directory."""
    from ronaf.compensation.cli import main

    cut = _edited(disc_plan_dir, tmp_path, "cut")
    text = (cut / "plan.csv").read_text()
    (cut / "plan.csv").write_text(text[: len(text) // 2 - 7])  # an interrupted copy: ends inside a row
    nan = _edited(disc_plan_dir, tmp_path, "nan")
    lines = (nan / "joints.csv").read_text().splitlines()
    f = lines[101].split(",")
    f[3] = "nan"
    lines[101] = ",".join(f)
    (nan / "joints.csv").write_text("\n".join(lines) + "\n")
    far = _edited(disc_plan_dir, tmp_path, "far")
    lines = (far / "joints.csv").read_text().splitlines()
    f = lines[51].split(",")
    f[2] = "2.6"  # q2 beyond the RX90's 2.40 rad
    lines[51] = ",".join(f)
    (far / "joints.csv").write_text("\n".join(lines) + "\n")
    for d, said in ((cut, f"{cut / 'plan.csv'} is truncated: it ends in the middle of line"),
                    (nan, f"{nan / 'joints.csv'} line 102 (setpoint 100): q3 is nan"),
                    (far, f"{far / 'joints.csv'}, setpoint 50 (t = 0.200 s): q2 = 2.6000 rad is beyond its limit 2.3998 rad")):
        assert main(["stream", str(d), "--connect", "tcp/127.0.0.1:9", "--timeout", "1"]) == 2
        err = capsys.readouterr().err
        assert said in err, err


def test_the_streamer_refuses_a_plan_beyond_the_joint_limits(disc_plan_dir):
    from dataclasses import replace

    import zenoh

    from ronaf.compensation.service.config import make_config
    from ronaf.compensation.service.streamer import Streamer
    from ronaf.models.errors import FileFormatError
    from tests.compensation.service.conftest import free_port

    plan = StreamPlan.from_dir(disc_plan_dir)
    q = plan.q.copy()
    q[7, 4] = -2.0  # q5 below -1.83 rad
    s = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    st = Streamer(s)
    try:
        with pytest.raises(FileFormatError, match=r"setpoint 7 \(t = 0.028 s\): q5 = -2.0000 rad is beyond its limit -1.8326"):
            st.load(replace(plan, q=q))
        assert st.corrector is None
    finally:
        st.close()
        s.close()


def test_arrays_as_written_are_not_hashed_again_but_the_streamer_hashes_what_it_is_sent(disc_plan_dir, tmp_path,
                                                                                       monkeypatch):
    """``ronaf stream`` trusts a plan.npz whose size and modification time are the ones plan.json
    recorded (no 41 MB hash at each start); a copy without its times is hashed; bytes changed in
    place behind a restored time pass the client but the streamer, which hashes every plan it is
    sent, refuses them by name."""
    import os

    from ronaf.compensation.precomp import plandir
    from ronaf.compensation.service.plans import pack_files

    d = tmp_path / "plan"
    shutil.copytree(disc_plan_dir, d)  # copy2: the times kept
    calls = []
    real = plandir._sha256
    monkeypatch.setattr(plandir, "_sha256", lambda b: calls.append(len(b)) or real(b))
    plandir._VERIFIED.clear()
    files = plandir.stream_payload(d)
    assert "plan.npz" in files and calls == []
    f = d / "plan.npz"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))  # a copy's new time: hashed
    assert "plan.npz" in plandir.stream_payload(d) and len(calls) == 1
    data = bytearray(f.read_bytes())
    st = f.stat()
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns - 10**9))  # the recorded time restored
    monkeypatch.setattr(plandir, "_sha256", real)
    plandir._VERIFIED.clear()
    packed = packed_arrays(pack_files(plandir.stream_payload(d)))
    with pytest.raises(FileFormatError, match="SHA-256"):
        StreamPlan.from_packed(*packed, "streamer-side")


def test_compressed_arrays_are_read_too(disc_plan_dir):
    """plan.npz is read as views of its bytes where it is stored uncompressed (as ronaf plan writes
    it); written by np.savez_compressed it is read by numpy instead: the same columns."""
    from ronaf.compensation.precomp.plandir import _npz_columns

    data = (disc_plan_dir / "plan.npz").read_bytes()
    with np.load(io.BytesIO(data)) as z:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: z[k] for k in z.files})
    a, b = _npz_columns(data, disc_plan_dir / "plan.npz"), _npz_columns(buf.getvalue(), disc_plan_dir / "plan.npz")
    assert a[2] == b[2] and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
    plan = StreamPlan.from_dir(disc_plan_dir)  # the plan's arrays are its own, not views of the file's bytes
    assert all(getattr(plan, k).flags.writeable and getattr(plan, k).flags.owndata for k in ("t", "p_I", "p_cmd_I", "F_I", "q"))
