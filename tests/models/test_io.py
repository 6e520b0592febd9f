"""Reading uncompressed .npz and zip archives held in memory without copying (``models.io``)."""

import io
import zipfile

import numpy as np
import pytest

from ronaf.models.io import npz_arrays, stored_members


def _npz(save=np.savez, **arrays) -> bytes:
    buf = io.BytesIO()
    save(buf, **arrays)
    return buf.getvalue()


def test_npz_arrays_are_what_numpy_reads():
    rng = np.random.default_rng(1)
    arrays = {"f": rng.normal(size=1000), "i": np.arange(7, dtype=np.int8), "u": np.array(["cut", "air"]),
              "F": np.asfortranarray(rng.normal(size=(30, 4))), "s": np.array(3.5), "e": np.zeros((0, 3))}
    data = _npz(**arrays)
    got = npz_arrays(data)
    with np.load(io.BytesIO(data)) as want:
        assert sorted(got) == sorted(want.files)
        for k in want.files:
            assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape
            np.testing.assert_array_equal(got[k], want[k])
    assert not got["f"].flags.writeable  # a view into the bytes


def test_members_of_a_stored_zip_are_views_and_bad_archives_are_named():
    inner = _npz(a=np.arange(10.0))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr("plan.json", b'{"x": 1}')
        z.writestr("plan.npz", inner)
    data = buf.getvalue()
    m = stored_members(data)
    assert bytes(m["plan.json"]) == b'{"x": 1}' and bytes(m["plan.npz"]) == inner
    np.testing.assert_array_equal(npz_arrays(m["plan.npz"])["a"], np.arange(10.0))
    with pytest.raises(ValueError, match="compressed"):
        npz_arrays(_npz(np.savez_compressed, a=np.arange(10.0)))
    with pytest.raises(ValueError, match="not a zip"):
        stored_members(b"not a zip at all")
    with pytest.raises(ValueError):
        npz_arrays(inner[: len(inner) // 2])  # truncated: its directory is gone
    with pytest.raises(ValueError, match="object array"):
        npz_arrays(_npz(o=np.array([{"a": 1}], dtype=object)))
