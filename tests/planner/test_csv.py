"""plan_csv: the CSV the plan directory's files are written with."""

import csv
import io

import numpy as np

from ronaf.planner.plan import plan_csv


def _reference(rows: dict, fmt: dict) -> str:
    """The same table through the csv module, one formatted field at a time."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(rows))
    cols = [[format(x, fmt[k]) if k in fmt else str(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
            for k, v in rows.items()]
    w.writerows(zip(*cols))
    return buf.getvalue()


def test_the_table_is_what_the_csv_module_writes_field_by_field():
    rng = np.random.default_rng(3)
    n = 500
    rows = {"t": np.arange(n) * 0.004, "x": rng.normal(0, 1e-3, n), "fz": rng.normal(0, 10, n),
            "kind": np.array(["cut", "ramp", "retract", "travel"])[rng.integers(0, 4, n)], "layer": rng.integers(0, 5, n),
            "v": np.abs(rng.normal(0, 1e-3, n))}
    fmt = {"t": ".3f", "x": ".9g", "fz": ".5g", "v": "+.4e"}  # "+.4e" has no printf twin: formatted one by one
    text = plan_csv(rows, fmt)
    assert text == _reference(rows, fmt)
    back = list(csv.reader(io.StringIO(text)))
    assert back[0] == list(rows) and len(back) == n + 1
    np.testing.assert_allclose([float(r[1]) for r in back[1:]], rows["x"], rtol=1e-8)
    quoted = {"note": ["a,b", 'say "hi"', "plain"], "k": np.array([1, 2, 3])}  # fields the dialect must quote
    assert plan_csv(quoted) == _reference(quoted, {})
    assert list(csv.reader(io.StringIO(plan_csv(quoted))))[1] == ["a,b", "1"]
